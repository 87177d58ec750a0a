# Two images from one file; the entry point is `flappy-dist` in both:
#   docker build -f deploy/Dockerfile --target server -t flappy-dist-server .   # the replay
#       server alone, on the core install (no torch, gymnasium or tensorboard)
#   docker build -f deploy/Dockerfile -t flappy-dist:cpu .    # learner, actors, eval, ...
#   docker build -f deploy/Dockerfile -t flappy-dist:cuda \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .   # a GPU learner
FROM python:3.11-slim AS base
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
RUN useradd --uid 1000 --create-home flappy && mkdir -p /data && chown flappy /data

# The replay server (and stats, health, checkpoint, bench replay): `pip install .`, the core.
FROM base AS server
COPY pyproject.toml README.md ./
COPY flappy_dist ./flappy_dist
COPY protos ./protos
RUN pip install .
# Configs ship in the package (--config cpu); this copy lets paths such as configs/cpu.yaml
# resolve too. Kubernetes mounts its own.
COPY configs ./configs
USER flappy
EXPOSE 8000 8001 9090
ENTRYPOINT ["flappy-dist"]
CMD ["--help"]

# Everything that trains or plays: the core and the extras train, paper and plot.
FROM base AS trainer
ARG TORCH_VERSION=2.13.0
# Where torch comes from: the CPU wheels by default (actors, a CPU learner).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
# torch first, from its own index, so that the project's `torch>=2.2` is already satisfied.
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"
COPY pyproject.toml README.md ./
COPY flappy_dist ./flappy_dist
COPY protos ./protos
# train: torch, gymnasium, tensorboard; paper: the authors' weights (eval paper:NAME, the eval
# Job); plot: analyze's figures.
RUN pip install '.[train,paper,plot]'
COPY configs ./configs
USER flappy
EXPOSE 8000 8001 9090 6006
ENTRYPOINT ["flappy-dist"]
CMD ["--help"]

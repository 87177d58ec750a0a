# One image, three roles: `flappy-dist server | learner | actor ...` (the entry point).
#   docker build -f deploy/Dockerfile -t flappy-dist:cpu .
#   docker build -f deploy/Dockerfile -t flappy-dist:cuda \
#       --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .   # a GPU learner
FROM python:3.11-slim

ARG TORCH_VERSION=2.13.0
# Where torch comes from: the CPU wheels by default (actors, server, a CPU learner).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /app
# torch first, from its own index, so that the project's `torch>=2.2` is already satisfied.
RUN pip install --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"
COPY pyproject.toml README.md ./
COPY flappy_dist ./flappy_dist
COPY protos ./protos
# paper: the authors' weights (eval paper:NAME, the eval Job); plot: analyze's figures.
RUN pip install '.[paper,plot]'
# Configs ship in the package (--config cpu); this copy lets paths such as configs/cpu.yaml
# resolve too. Kubernetes mounts its own.
COPY configs ./configs
RUN useradd --uid 1000 --create-home flappy && mkdir -p /data && chown flappy /data
USER flappy
EXPOSE 8000 8001 9090 6006
ENTRYPOINT ["flappy-dist"]
CMD ["--help"]

# docker compose -f deploy/compose.yaml up --build --scale actor=8     (or: make compose-up ACTORS=8)
# The server keeps its checkpoints in a volume and comes back from the newest; the learner
# resumes from its run volume; actors are cattle. TensorBoard on http://localhost:6006,
# Prometheus metrics on http://localhost:9090/metrics.
name: flappy-dist

x-flappy: &flappy
  image: flappy-dist:cpu
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  stop_grace_period: 30s

services:
  server:
    <<: *flappy
    command:
      - server
      - --config=configs/cpu.yaml
      - --host=0.0.0.0
      - --port=8000
      - --checkpoint-dir=/data/checkpoints
      - --checkpoint-every=600
      - --metrics-port=9090
    volumes:
      - checkpoints:/data/checkpoints
    ports:
      - "8000:8000"
      - "9090:9090"
    healthcheck:
      test: ["CMD", "flappy-dist", "health", "--server=127.0.0.1:8000", "--timeout=3"]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s

  learner:
    <<: *flappy
    command:
      - learner
      - --server=server:8000
      - --config=configs/cpu.yaml
      - --run-dir=/data/run
      - --resume
    volumes:
      - run:/data/run
    depends_on:
      server:
        condition: service_healthy

  actor:
    <<: *flappy
    # No --seed: each replica draws its own (printed in its log).
    command:
      - actor
      - --server=server:8000
      - --config=configs/cpu.yaml
    depends_on:
      server:
        condition: service_healthy

  tensorboard:
    <<: *flappy
    entrypoint: ["tensorboard"]
    command: ["--logdir=/data/run/tensorboard", "--host=0.0.0.0", "--port=6006"]
    volumes:
      - run:/data/run:ro
    ports:
      - "6006:6006"

volumes:
  checkpoints:
  run:

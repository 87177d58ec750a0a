# make deploy-secrets && make compose-up ACTORS=8
#   (docker compose -f deploy/compose.yaml up --build --detach --scale actor=8)
# `make deploy-secrets` writes deploy/secrets/: a CA and the server's certificate (for the
# names server, localhost, 127.0.0.1) and a token per role. Every call but health needs a
# token; everything travels over TLS. The server keeps its checkpoints in a volume and comes
# back from the newest; the learner resumes from its run volume; actors are cattle.
# TensorBoard on http://localhost:6006, Prometheus metrics on http://localhost:9090/metrics.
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
    image: flappy-dist-server  # the Dockerfile's server stage: the core install, no torch
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      target: server
    command:
      - server
      - --config=configs/cpu.yaml
      - --host=0.0.0.0
      - --port=8000
      - --control-port=8001
      - --auth-file=/run/secrets/auth.yaml
      - --tls-cert=/run/secrets/server.pem
      - --tls-key=/run/secrets/server.key
      - --checkpoint-dir=/data/checkpoints
      - --checkpoint-every-seconds=600
      - --metrics-port=9090
    secrets: [auth.yaml, server.pem, server.key, ca.pem]
    volumes:
      - checkpoints:/data/checkpoints
    ports:
      - "8000:8000"
      - "8001:8001"  # the control port: ServerInfo, checkpoints, parameters
      - "9090:9090"
    healthcheck:  # on the control port: answers under any insert load, and says when the
      test:       # replay port's event loop has hung (NOT_SERVING after 10 s)
        - CMD
        - flappy-dist
        - health
        - --server=localhost:8001
        - --tls-ca=/run/secrets/ca.pem
        - --timeout=3
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s

  learner:
    <<: *flappy
    command:
      - learner
      - --server=server:8000
      - --tls-ca=/run/secrets/ca.pem
      - --token-file=/run/secrets/learner.token
      - --config=configs/cpu.yaml
      - --run-dir=/data/run
      - --resume
    secrets: [ca.pem, learner.token]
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
      - --tls-ca=/run/secrets/ca.pem
      - --token-file=/run/secrets/actor.token
      - --config=configs/cpu.yaml
    secrets: [ca.pem, actor.token]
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

secrets:
  auth.yaml: {file: secrets/auth.yaml}
  server.pem: {file: secrets/server.pem}
  server.key: {file: secrets/server.key}
  ca.pem: {file: secrets/ca.pem}
  learner.token: {file: secrets/learner.token}
  actor.token: {file: secrets/actor.token}

volumes:
  checkpoints:
  run:

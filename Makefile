# One command to set up, one to test:  make test   (set-up happens by itself on first use)
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
FD     := $(VENV)/bin/flappy-dist

# Knobs of the run targets:  make actor SERVER=10.0.0.5:8000 N=16   (make help lists targets)
CONFIG     ?= cpu
HOST       ?= 127.0.0.1
PORT       ?= 8000
SERVER     ?= $(HOST):$(PORT)
N          ?=
ACTORS     ?= 1
MINUTES    ?= 10
RUN_DIR    ?=
RESUME     ?=
# CHECKPOINT: the shipped model (docs/results.md), or e.g. paper:LIDAR_AVG_16steps_15px
CHECKPOINT ?= flappy_dist/assets/cpu-60min.pt
EPISODES   ?= 20
SCORE_LIMIT ?= 100
FAULTS     ?= 40
NET_FAULTS ?= 100
CHAOS_CONFIG ?= cpu
SEED       ?= 0

.PHONY: help install test test-core test-fast fuzz lint proto bench-env bench-replay bench-peers bench-learner bench-scale clean \
        run ablate gpu-check server actor learner stats eval play analyze plot tensorboard chaos chaos-net chaos-net-quick soak \
        k8s-configs k8s-render k8s-eval k8s-scale compose-up deploy-secrets k8s-secrets

help:                  ## this list
	@grep -E '^[a-z0-9-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/:.*## /\t/' | expand -t 16

install: $(VENV)/.installed  ## make .venv/ with everything the tests need

# torch first, pinned to the CPU build on this disk: a looser range would pull a CUDA build.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[train,dev,bench]'
	touch $@

# Tests run in TEST_JOBS processes at once (pytest-xdist; 0: one process, in file order).
TEST_JOBS ?= 3
test: install          ## every test, slow ones included (what CI runs): the replay tests on the core install of CORE_PYTHONS, the rest here
	$(PY) -m pytest -q -n $(TEST_JOBS) -m "not core"
	$(MAKE) --no-print-directory test-core

# The replay tests (tests/conftest.py: CORE_FILES) on the core install, without torch, in a venv
# of each Python of CORE_PYTHONS made with pyenv. A Python that is missing fails the target, and
# says so; FLAPPY_DIST_SKIP_MISSING=1 skips it instead.
CORE_PYTHONS ?= 3.13
test-core:             ## the replay tests on the core install (no torch) of Python CORE_PYTHONS (pyenv)
	@set -e; for version in $(CORE_PYTHONS); do \
	  prefix=$$(pyenv prefix $$version 2>/dev/null) || prefix=; \
	  if [ -z "$$prefix" ]; then \
	    echo "test-core: no Python $$version (pyenv install $$version)"; \
	    if [ "$$FLAPPY_DIST_SKIP_MISSING" = 1 ]; then continue; else exit 1; fi; \
	  fi; \
	  venv=.venv-core$$version; \
	  if [ ! -f $$venv/.installed ] || [ pyproject.toml -nt $$venv/.installed ]; then \
	    rm -rf $$venv; $$prefix/bin/python3 -m venv $$venv; \
	    $$venv/bin/pip install --quiet --upgrade pip; \
	    $$venv/bin/pip install --quiet . gymnasium ale-py pytest pytest-xdist hypothesis; \
	    touch $$venv/.installed; \
	  fi; \
	  echo "test-core: Python $$version, core install, no torch"; \
	  FLAPPY_DIST_CORE=1 $$venv/bin/python -m pytest -q -n $(TEST_JOBS) -m core -p no:cacheprovider; \
	done

test-fast: install     ## skip the tests marked slow
	$(PY) -m pytest -q -n $(TEST_JOBS) -m "not slow"

FUZZ_EXAMPLES ?= 3000
fuzz: install          ## the replay server's fuzz test on FUZZ_EXAMPLES new random requests (make test: 300 fixed ones)
	FLAPPY_DIST_FUZZ=random FLAPPY_DIST_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) $(PY) -m pytest -q \
	  tests/test_security.py -k random_and_mutated

lint: install          ## ruff check and format --check
	$(VENV)/bin/ruff check flappy_dist tests protos
	$(VENV)/bin/ruff format --check flappy_dist tests protos

proto: install         ## regenerate flappy_dist/proto/ from protos/
	$(PY) protos/generate.py

bench-env: install     ## env speed against the reference, on one core
	$(VENV)/bin/flappy-dist bench env

run: install           ## server (on PORT), ACTORS actors and a learner here, for MINUTES minutes (RESUME=RUN_DIR: go on with that run)
	$(FD) run $(if $(RESUME),--resume $(RESUME),--config $(CONFIG)) --actors $(ACTORS) \
	  --minutes $(MINUTES) --port $(PORT) $(if $(RUN_DIR),--run-dir $(RUN_DIR))

# ablate: every variant of VARIANTS x SEEDS trained MINUTES each (or STEPS learner updates),
# one after another, then compared
VARIANTS   ?= configs/ablations/cpu.yaml
SEEDS      ?= 1
ablate: install        ## VARIANTS (configs/ablations/cpu.yaml) x SEEDS, MINUTES (or STEPS updates) each: a table of pipes per crash
	$(FD) ablate --config $(CONFIG) --variants $(VARIANTS) --seeds $(SEEDS) \
	  $(if $(STEPS),--train-steps $(STEPS),--minutes $(MINUTES)) \
	  $(if $(RUN_DIR),--out $(RUN_DIR))

server: install        ## the replay server on HOST:PORT
	$(FD) server --config $(CONFIG) --host $(HOST) --port $(PORT)

actor: install         ## one actor (N envs; default: the config's), writing to SERVER
	$(FD) actor --server $(SERVER) --config $(CONFIG) $(if $(N),--envs $(N))

learner: install       ## the learner, from SERVER into RUN_DIR (default runs/learner), resuming
	$(FD) learner --server $(SERVER) --config $(CONFIG) --run-dir $(or $(RUN_DIR),runs/learner) --resume

stats: install         ## the server's tables, limiter, params and actors' scores
	$(FD) stats --server $(SERVER)

eval: install          ## EPISODES greedy episodes of CHECKPOINT (default: the shipped model)
	$(FD) eval --checkpoint $(CHECKPOINT) --episodes $(EPISODES) --score-limit $(SCORE_LIMIT)

play: install          ## one greedy episode of CHECKPOINT as play.gif (rays, private zone)
	$(FD) play --checkpoint $(CHECKPOINT) --out play.gif

analyze: install       ## the paper's figures of CHECKPOINT (embeddings, attention, Q-values) in analysis/
	$(FD) analyze --checkpoint $(CHECKPOINT) --out analysis

chaos: install         ## FAULTS (40) seeded faults (SEED) in a small training run: what survived each (docs/reliability.md)
	$(FD) chaos --config tests/tiny.yaml --set learner.train_steps=60000 --faults $(FAULTS) \
	  --seed $(SEED) $(if $(RUN_DIR),--run-dir $(RUN_DIR))

chaos-net: install     ## NET_FAULTS (100) seeded faults of nine kinds (SEED) on the config users train with (CHAOS_CONFIG, cpu: a 200,000-item table), each process on a network namespace of its own (root): cut, slow and partitioned links, a full disk, a torn checkpoint, kills, stalls; then 3 minutes of training and a stop (docs/reliability.md)
	$(FD) chaos --hosts netns --config $(CHAOS_CONFIG) \
	  --set learner.train_minutes=240 --set learner.train_steps=null \
	  --faults $(NET_FAULTS) --seed $(SEED) --min-gap-seconds 1 --max-gap-seconds 4 \
	  --stall-seconds 16 --finish-minutes 3 $(if $(RUN_DIR),--run-dir $(RUN_DIR)) $(if $(JSON),--json $(JSON))

chaos-net-quick: install  ## chaos-net on tests/tiny.yaml (a small table: faster faults)
	$(MAKE) --no-print-directory chaos-net CHAOS_CONFIG=tests/tiny.yaml

soak: install          ## 30 minutes of a server, a learner and 4 actors (CONFIG, a 50k table): memory slopes, errors
	$(FD) chaos --config $(CONFIG) --set replay.tables.0.max_size=50000 --actors 4 --faults 0 \
	  --minutes 30 $(if $(RUN_DIR),--run-dir $(RUN_DIR))

bench-replay: install  ## the replay server's speed and memory (--tls: also over TLS)
	$(FD) bench replay

# Reverb 0.14.0 needs TensorFlow and Python <= 3.11: a venv of its own, never imported by us.
REVERB_VENV := .venv-reverb
$(REVERB_VENV)/.installed:
	$(PYTHON) -m venv $(REVERB_VENV)
	$(REVERB_VENV)/bin/pip install --quiet --upgrade pip
	$(REVERB_VENV)/bin/pip install --quiet 'dm-reverb[tensorflow]==0.14.0'
	touch $@

PEER_ROUNDS ?= 3
WORKLOAD    ?= all
bench-peers: install $(REVERB_VENV)/.installed  ## bench replay and Reverb 0.14.0 side by side on WORKLOAD (all: the LIDAR, ALE Pong and Breakout, MuJoCo HalfCheetah), PEER_ROUNDS rounds in turn and their medians (~25 minutes; builds .venv-reverb)
	$(FD) bench replay --workload $(WORKLOAD) --peer reverb --peer-python $(REVERB_VENV)/bin/python \
	  --rounds $(PEER_ROUNDS)

bench-learner: install ## learner updates/s on batches in memory and from a server
	$(FD) bench learner

# gpu-check: what a GPU machine gives gpu.yaml, in <= 10 minutes; the figures land in GPU_CHECK/
GPU_CHECK  ?= gpu-check
GPU_ACTORS ?= 8
gpu-check: install     ## on a CUDA machine: bench learner (gpu.yaml), a 5-minute run, its eval: GPU_CHECK/
	mkdir -p $(GPU_CHECK)
	$(FD) bench learner --configs gpu --device cuda --seconds 20 --json > $(GPU_CHECK)/bench-learner.json
	$(FD) run --config gpu --minutes 5 --actors $(GPU_ACTORS) --port 0 --run-dir $(GPU_CHECK)/run \
	  --eval-every-minutes 2.5 > $(GPU_CHECK)/run.out 2>&1
	$(FD) eval --checkpoint $(GPU_CHECK)/run --steps 100000 --envs 16 --seed 2000000 --json \
	  > $(GPU_CHECK)/eval.json
	@echo "figures: $(GPU_CHECK)/bench-learner.json, $(GPU_CHECK)/run/curve.csv, $(GPU_CHECK)/eval.json"

bench-scale: install   ## one server against 1 to 1,024 streams, then 16 actors and a learner
	$(FD) bench scale

plot: install          ## RUN_DIR/curve.csv as RUN_DIR/curve.png
	$(FD) plot $(RUN_DIR)

tensorboard: install   ## TensorBoard over runs/ on http://localhost:6006
	$(VENV)/bin/tensorboard --logdir runs

# deploy-secrets: a CA, the server's certificate for HOSTS, and a token per role, in SECRETS
SECRETS    ?= deploy/secrets
HOSTS      ?= server,flappy-dist-server,localhost,127.0.0.1
deploy-secrets: install  ## TLS files and tokens for compose/k8s (HOSTS: the server's names)
	$(FD) certs $(SECRETS) --hosts $(HOSTS)
	rm -f $(SECRETS)/auth.yaml
	for role in learner actor viewer; do \
	  $(FD) token new --role $$role --auth-file $(SECRETS)/auth.yaml --out $(SECRETS)/$$role.token; \
	done

k8s-secrets:           ## the Secret flappy-dist-secrets from SECRETS, in the current context
	kubectl create secret generic flappy-dist-secrets --from-file=$(SECRETS) \
	  --dry-run=client -o yaml | kubectl apply -f -

k8s-configs:           ## copy configs/ into deploy/k8s/base/configs/ (the ConfigMap's files; a test checks them)
	cp configs/cpu.yaml configs/paper.yaml configs/gpu.yaml deploy/k8s/base/configs/

k8s-render:            ## the Kubernetes manifests (deploy/k8s; OVERLAY=gpu for a GPU learner)
	kubectl kustomize deploy/k8s$(if $(OVERLAY),/overlays/$(OVERLAY))

k8s-eval:              ## the paper's 500 uncapped episodes as a Kubernetes Job of 50 shards (deploy/k8s/eval)
	kubectl apply -k deploy/k8s/eval

k8s-scale:             ## ACTORS actor pods in the current kubectl context
	kubectl scale deployment/flappy-dist-actor --replicas=$(ACTORS)

compose-up:            ## server, learner, ACTORS actors and TensorBoard with Docker Compose
	docker compose -f deploy/compose.yaml up --build --detach --scale actor=$(ACTORS)

clean:
	rm -rf $(VENV) $(REVERB_VENV) .pytest_cache build *.egg-info

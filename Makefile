# One command to set up, one to test:  make test   (set-up happens by itself on first use)
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python

.PHONY: install test test-fast lint proto bench-env clean

install: $(VENV)/.installed

# torch first, pinned to the CPU build on this disk: a looser range would pull a CUDA build.
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@

test: install          ## every test, slow ones included (what CI runs)
	$(PY) -m pytest -q

test-fast: install     ## skip the tests marked slow
	$(PY) -m pytest -q -m "not slow"

lint: install
	$(VENV)/bin/ruff check flappy_dist tests protos
	$(VENV)/bin/ruff format --check flappy_dist tests protos

proto: install         ## regenerate flappy_dist/proto/ from protos/
	$(PY) protos/generate.py

bench-env: install     ## env speed against the reference, on one core
	$(VENV)/bin/flappy-dist bench env

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info

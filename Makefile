# One entry point for people and CI. Every target sets itself up (Python 3.12 venv).
PY312 ?= $(shell PYENV_VERSION=3.12.1 pyenv which python 2>/dev/null || command -v python3.12 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup generate demo test test-slow test-cuda lint bench reproduce clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PY312) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev,lerobot,ray]"
	@touch $(STAMP)

setup: $(STAMP)

## The main job on its built-in default: the quickstart dataset (about a minute on a CPU)
generate: $(STAMP)
	$(PY) -m datagen datasets/quickstart.toml --out data/quickstart

## A two-phase dam break: PNG frames in out/demo and its conservation figures
demo: $(STAMP)
	$(PY) -m torchmix.demo

## The test suite (CPU)
test: $(STAMP)
	$(PY) -m pytest -q

## The longer CPU tests (minutes each; not in `make test`)
test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

## GPU tests (on the GPU host)
test-cuda: $(STAMP)
	$(PY) -m pytest -q -m cuda

lint: $(STAMP)
	$(PY) -m ruff check torchmix datagen models tests

bench: $(STAMP)
	$(PY) -m torchmix.bench

reproduce: $(STAMP)
	$(PY) -m torchmix.reproduce --out docs/reproduction

clean:
	rm -rf $(VENV) out

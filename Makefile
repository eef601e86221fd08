# lerobot_hiervla: set-up, the embedded demo, the test suite.
# `make quickstart` and `make test` run `make setup` first when it is needed (stamp file in .venv).
SHELL := /bin/bash
.DEFAULT_GOAL := help

# lerobot 0.6 needs Python 3.12; pyenv's shim may not expose it, so look in pyenv's versions too.
PYTHON312 ?= $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12; do \
	  if command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; assert sys.version_info[:2]==(3,12)' 2>/dev/null; then command -v $$p; break; fi; done)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.hiervla-setup
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export HF_HUB_OFFLINE ?= 1
export TOKENIZERS_PARALLELISM ?= false

.PHONY: help setup quickstart test test-fast bench clean

help:
	@echo "make setup   - .venv (Python 3.12), editable install, LIBERO usable offline"
	@echo "make quickstart - tiny VLM + LIBERO expert demos -> stage 1 -> stage 2 -> lerobot-eval on LIBERO"
	@echo "make test    - the whole test suite"
	@echo "make bench   - hiervla-bench --quick (SmolVLA / Diffusion Policy side by side)"

$(STAMP): pyproject.toml
	@test -n "$(PYTHON312)" || { echo "Python 3.12 not found (needed by lerobot 0.6). Install it or pass PYTHON312=/path/to/python3.12"; exit 1; }
	@test -x $(PY) || $(PYTHON312) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[libero,test,bench]'
	$(VENV)/bin/hiervla-libero-setup --check
	@touch $(STAMP)

setup: $(STAMP)

quickstart: $(STAMP)
	$(VENV)/bin/hiervla-quickstart --out .quickstart

test: $(STAMP)
	$(PY) -m pytest -q tests

test-fast: $(STAMP)
	$(PY) -m pytest -q tests -m "not slow and not sim"

bench: $(STAMP)
	$(VENV)/bin/hiervla-bench --quick --json outputs/bench.json --plot docs/latency_vs_horizon.png --doc docs/benchmarks.md

clean:
	rm -rf .quickstart outputs .pytest_cache

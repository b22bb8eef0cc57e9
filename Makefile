# Two commands set up a fresh machine: `make demo` (setup + main job) and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
export FAVLA_CACHE_DIR ?= $(CURDIR)/.cache
export WANDB_MODE ?= offline
export MUJOCO_GL ?= egl

.PHONY: setup demo test bench-model bench-sim bench-train clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

setup: $(BIN)/python
	$(BIN)/pip install -e ".[test]"

demo: setup
	$(BIN)/python -m favla.demo

test: setup
	$(BIN)/python -m pytest -q tests

clean:
	rm -rf .cache data checkpoints wandb runs

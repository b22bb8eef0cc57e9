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

# Two pytest workers, one test file each at a time (module fixtures stay shared): the suite is compile-bound and two
# processes keep both cores of the CI machine busy (cold clean clone: pytest 958 s -> 788 s,
# experiments/results/ci_time_cpu.md); more workers each hold their own compiled functions, so raise TEST_WORKERS
# with memory to spare.
TEST_WORKERS ?= 2

test: setup
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

clean:
	rm -rf .cache data checkpoints wandb runs

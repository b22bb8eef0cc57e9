# Two commands set up a fresh machine: `make demo` (setup + main job) and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
export FAVLA_CACHE_DIR ?= $(CURDIR)/.cache
export WANDB_MODE ?= offline
export MUJOCO_GL ?= egl

.PHONY: setup lock demo test notebook clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

# constraints.txt pins the development / CI environment to the versions the suite last passed with. The install is
# editable (code changes need no reinstall), so it reruns only when pyproject.toml or constraints.txt changes.
setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml constraints.txt | $(BIN)/python
	$(BIN)/pip install -c constraints.txt -e ".[test]"
	# openpi-client (tests/test_serve.py drives the server with it) pins numpy<2, which its msgpack-numpy and
	# websocket client do not need: installed without its dependencies, so the env keeps numpy 2.
	$(BIN)/pip install --no-deps openpi-client==0.1.2
	touch $@

# Re-resolve the newest versions pyproject.toml allows in a scratch venv and pin them (then `make test`, bring
# constraints.txt's header up to date, commit both).
lock:
	rm -rf .lock-venv && $(PYTHON) -m venv .lock-venv && .lock-venv/bin/pip install -q --upgrade pip
	.lock-venv/bin/pip install -q -e ".[test]"
	{ grep '^#' constraints.txt; .lock-venv/bin/pip freeze --exclude-editable; } > constraints.txt.tmp
	mv constraints.txt.tmp constraints.txt && rm -rf .lock-venv

demo: setup
	$(BIN)/python -m favla.demo

# Two pytest workers, one test file each at a time (module fixtures stay shared): the suite is compile-bound and two
# processes keep both cores of the CI machine busy (experiments/results/ci_time_cpu.md); more workers each hold their own compiled functions, so raise TEST_WORKERS
# with memory to spare.
TEST_WORKERS ?= 2

test: setup
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

# The frequency-trace notebook in JupyterLab, on FAVLA_CHECKPOINT (default checkpoints/gear: `python -m favla.train
# --config gear`; runs/demo/checkpoint after `make demo`). The test suite executes the same notebook headless.
notebook: setup
	$(BIN)/pip install -c constraints.txt -e ".[notebook]"
	FAVLA_CWD=$(CURDIR) $(BIN)/jupyter lab experiments/notebooks/frequency_traces.ipynb

clean:
	rm -rf .cache data checkpoints wandb runs

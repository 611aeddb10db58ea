# The two commands of the README: `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed-$(shell $(PYTHON) -c "import hashlib,sys;print(hashlib.sha1(open('pyproject.toml','rb').read()).hexdigest()[:10])")

.PHONY: setup demo test test-slurm lint typecheck pytest bench clean help

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed 's/:.*## /\t/'

setup: $(STAMP)  ## create .venv and install the project with every extra

$(STAMP): pyproject.toml
	$(PYTHON) -c "import sys; assert sys.version_info >= (3, 11), 'Python 3.11+ is needed'"
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	rm -f $(VENV)/.installed-*
	touch $@

demo: setup  ## run the default study (headless, oracle teacher) and show results and the plot
	$(BIN)/amps run deploy/studies/demo.toml

test: lint typecheck pytest  ## lint, type-check and run the default test suite

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: setup
	$(BIN)/mypy

pytest: setup  ## the default test suite, a worker per core (at most 4), each test file in one worker
	$(BIN)/pytest -n auto --maxprocesses 4 --dist loadfile

test-slurm: setup  ## the tests that bring up a one-node SLURM cluster (CI runs them; needs root and deploy/slurm/test-cluster.sh install)
	$(BIN)/pytest -m slurm

bench: setup  ## print the benchmark figures
	$(BIN)/python -m bench.bench_bus
	$(BIN)/python -m bench.bench_learner
	$(BIN)/python -m bench.bench_active
	$(BIN)/python -m bench.bench_feedback_model
	$(BIN)/python -m bench.bench_phi_reach
	$(BIN)/python -m bench.bench_trainer
	$(BIN)/python -m bench.bench_recorder
	$(BIN)/python -m bench.bench_console
	MUJOCO_GL=egl $(BIN)/python -m bench.bench_blocks

clean:  ## remove the virtualenv and caches (run folders stay)
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache

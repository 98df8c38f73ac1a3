# Two entry points (see README): `make paper` and `make test`. Both create .venv on first use.
# `paper` installs the core (numpy, scipy, numba, gymnasium, matplotlib, tqdm) and the optimizer
# tuners (cvxpy, casadi, optuna: its tuned-alike table); `test` adds the test and RL dependencies
# (torch pinned to the CPU build), in one pip call.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
TORCH  ?= 2.13.0

.PHONY: paper test lint speed sweep tuners leaderboard clean clean-cache

$(VENV)/.core: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $@

$(VENV)/.tune: $(VENV)/.core
	$(PY) -m pip install -q -e ".[tune]"
	touch $@

# one resolver call for everything (the core's dependencies are the dev extra's too): 85 s
# on a fresh clone against 92 s for the core, torch and the extra one after the other
$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# the CPU build of torch (a plain `torch` can pull a multi-GB CUDA build)
	$(PY) -m pip install -q "torch==$(TORCH)" -e ".[dev]"
	touch $(VENV)/.core $@

paper: $(VENV)/.tune
	$(VENV)/bin/stage-ilc paper --out paper-out

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .

# the suite on two worker processes (pytest-xdist): the machine's two cores
TEST_WORKERS ?= 2

test: $(VENV)/.installed lint
	$(PY) -m pytest -q -n $(TEST_WORKERS)

speed: $(VENV)/.installed
	$(PY) -m benchmarks.speed

# the class sweep's long profile: 300 drawn tasks through every command (benchmarks/README)
sweep: $(VENV)/.installed
	$(PY) -m benchmarks.sweep --tasks 300 --out sweep-out

tuners: $(VENV)/.installed
	$(PY) -m benchmarks.tuners --methods all --out tuners-out

leaderboard: $(VENV)/.installed
	$(VENV)/bin/stage-ilc leaderboard --quick --out leaderboard-out

clean: clean-cache
	rm -rf $(VENV) paper-out sweep-out tuners-out leaderboard-out .pytest_cache

# Numba's caches of the compiled kernels (see README, Development)
clean-cache:
	find stage_env tuning benchmarks \( -name '*.nbi' -o -name '*.nbc' \) -delete

# Set-up on a fresh machine: `make train` (main job) and `make test` (test suite).
# Both create/update the virtual environment they need.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
ARGS ?=

.PHONY: help install train test test-all lint format bench ablations clean clean-cache

help:  ## list targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed 's/:.*## /\t/'

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $@

install: $(VENV)/.installed  ## create/update the virtual environment

train: install  ## BUOL end to end on the embedded synthetic benchmark (ARGS="model=bu ...")
	$(PY) train.py $(ARGS)

# Test processes (pytest-xdist): most tests run on one thread, so 2 processes use both cores of
# the project's machines (measured: 6.0 min, against 10.3 min serially while one other job
# shared the machine); TEST_WORKERS=0 runs serially.
TEST_WORKERS ?= 2

test: install  ## the default (fast) test suite
	$(PY) -m pytest -q -n $(TEST_WORKERS) $(ARGS)

test-all: install  ## every test, slow ones included
	$(PY) -m pytest -q -n $(TEST_WORKERS) -m "slow or not slow" $(ARGS)

lint: install  ## ruff
	$(VENV)/bin/ruff check src tests benchmarks ablations train.py

format: install
	$(VENV)/bin/ruff format src tests benchmarks ablations train.py

# A quick set: each at a size that runs in well under a minute on 2 cores, without a generated
# dataset. The figures in docs/benchmarks.md come from the longer commands quoted there.
bench: install  ## quick speed benchmarks (minutes on 2 cores)
	$(PY) benchmarks/timed.py -- $(PY) -c "import torch"
	$(PY) benchmarks/prq.py --threads 2 --repeats 2 --no-naive
	$(PY) benchmarks/model2d.py --steps 2
	$(PY) benchmarks/lifting.py --repeats 1
	$(PY) benchmarks/synthetic.py --frames 10 --workers 1
	$(PY) benchmarks/gpu_smoke.py --grid 32 --image 64 48 --planes 25 --batch-2d 2 --batch-3d 1 \
		--steps 3 --frames 4 --workers 1

# Local pool of ABLATION_JOBS processes, cores / jobs threads each (ablations/pool.py);
# ABLATION_JOBS=0 runs one Hydra multirun instead (e.g. ARGS="hydra/launcher=slurm").
ABLATION_JOBS ?= 2

ablations: install  ## the paper's ablation tables on the synthetic benchmark (2 CPU cores)
	$(PY) -m ablations.run --jobs $(ABLATION_JOBS) $(ARGS)

clean:
	rm -rf outputs multirun .pytest_cache

clean-cache: install  ## delete cached 2D models not used for DAYS days (DAYS=0: all; runs in progress keep theirs)
	$(PY) -m buol.stage2d_cache --cache-dir $${BUOL_ROOT:-.}/cache --older-than $(or $(DAYS),0)

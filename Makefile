# One-command set-up: every target creates .venv if missing and installs the
# project with the extras it needs, so a fresh machine needs only Python 3.11.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: help install demo test lint bench clean

help:
	@echo "make demo   - set up .venv and run the local demo (cloud pool + simulated plants)"
	@echo "make test   - set up .venv and run every check (pytest, ruff, mypy)"
	@echo "make bench  - run the benchmarks, figures land in benchmarks/out/"

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || { \
	  echo "error: '$(PYTHON) -m venv' failed; on Debian: apt-get install python3-venv"; exit 1; }
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[edge,cloud,dev]'
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m cloud_pool.demo

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

test: $(STAMP) lint
	$(PY) -m pytest

# Each benchmark prints its figures and writes them as JSON to benchmarks/out/.
bench: $(STAMP)
	@mkdir -p benchmarks/out
	$(PY) benchmarks/ddpc_step.py --json | tee benchmarks/out/ddpc_step.json
	$(PY) benchmarks/edge_footprint.py --json | tee benchmarks/out/edge_footprint.json
	$(PY) benchmarks/telemetry_cost.py --json | tee benchmarks/out/telemetry_cost.json
	$(PY) benchmarks/pool_capacity.py --json | tee benchmarks/out/pool_capacity.json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache

# One-command set-up: every target creates .venv if missing and installs it
# from the lock files only (docs/dependencies.md), so a fresh machine needs only
# Python 3.11 and gets exactly the versions the tests last passed with.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# The locks: everything the venv holds (all extras, the build backend, pip and
# uv), and the subsets a deployment installs, resolved within the first.
LOCK       := requirements.lock
LOCK_EDGE  := requirements-edge.lock
LOCK_CLOUD := requirements-cloud.lock
# One platform tag per lock; `make lock` checks that aarch64 (the usual edge
# board) resolves to the same pins, so one file serves both.
LOCK_PLATFORM := x86_64-unknown-linux-gnu
LOCK_PLATFORM_ALT := aarch64-unknown-linux-gnu

.PHONY: help install demo test lint bench lock clean

help:
	@echo "make demo   - set up .venv and run the local demo (cloud pool + simulated plants)"
	@echo "make test   - set up .venv and run every check (pytest, ruff, mypy)"
	@echo "make bench  - run the benchmarks, figures land in benchmarks/out/"
	@echo "make lock   - re-resolve the lock files from pyproject.toml (then: make test)"

# pip installs the lock with --require-hashes (every pin exact, every file
# hashed, nothing resolved), then the project itself with --no-deps and
# without build isolation, so its build backend also comes from the lock.
$(STAMP): $(LOCK) pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || { \
	  echo "error: '$(PYTHON) -m venv' failed; on Debian: apt-get install python3-venv"; exit 1; }
	$(PY) -m pip install --quiet --require-hashes --only-binary :all: -r $(LOCK)
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m lab.demo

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

# Re-resolve with the locked uv: the newest releases the ranges in
# pyproject.toml admit (docs/dependencies.md says how to check an upgrade).
# The build backend's requirements come from [build-system] of pyproject.toml.
UV_COMPILE = $(VENV)/bin/uv pip compile --quiet --python-version 3.11 --generate-hashes \
  --only-binary :all: --custom-compile-command 'make lock' pyproject.toml $(VENV)/lock-build.in
lock: $(STAMP)
	$(PY) -c 'import tomllib; b = tomllib.load(open("pyproject.toml", "rb"))["build-system"]; \
	  print(*b["requires"], "pip", sep="\n")' > $(VENV)/lock-build.in
	$(UV_COMPILE) --all-extras --upgrade --python-platform $(LOCK_PLATFORM) -o $(LOCK)
	$(UV_COMPILE) --all-extras -c $(LOCK) --python-platform $(LOCK_PLATFORM_ALT) -o $(VENV)/lock-alt.txt
	@grep -E '^[A-Za-z0-9]|--hash' $(LOCK) > $(VENV)/lock-main.cmp
	@grep -E '^[A-Za-z0-9]|--hash' $(VENV)/lock-alt.txt > $(VENV)/lock-alt.cmp
	@cmp -s $(VENV)/lock-main.cmp $(VENV)/lock-alt.cmp || { \
	  echo "error: $(LOCK_PLATFORM_ALT) resolves to other pins than $(LOCK_PLATFORM):"; \
	  diff $(VENV)/lock-main.cmp $(VENV)/lock-alt.cmp; exit 1; }
	$(UV_COMPILE) --extra edge -c $(LOCK) --python-platform $(LOCK_PLATFORM) -o $(LOCK_EDGE)
	$(UV_COMPILE) --extra cloud -c $(LOCK) --python-platform $(LOCK_PLATFORM) -o $(LOCK_CLOUD)
	@echo "lock: done; review 'git diff *.lock', then run 'make test'"

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache

# Quick start: `make stream` runs the main job, `make test` runs the test suite.
# Both create ./.venv and install the package (with its test and video extras) on first use.
PYTHON ?= python3
VENV   := .venv
STAMP  := $(VENV)/.installed-stamp
ARGS   ?=

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q -e ".[test,video]"
	touch $(STAMP)

.PHONY: setup stream test test-all bench format
setup: $(STAMP)

stream: $(STAMP)
	$(VENV)/bin/xsv-stream $(ARGS)

PYTEST := JAX_PLATFORMS=cpu $(VENV)/bin/python -m pytest -q -n 2 --dist loadfile

# the default tier; `make test-all` adds the slow tier (what CI runs)
test: $(STAMP)
	$(PYTEST) -m "not slow"

test-all: $(STAMP)
	$(PYTEST)

bench: $(STAMP)
	$(VENV)/bin/xsv-bench $(ARGS)

# what tests/test_lint.py checks: ruff's formatter, then its lint rules with their fixes
LINTED := xsv_jax convert tests tools benchmarks examples notebooks
format: $(STAMP)
	$(VENV)/bin/ruff format $(LINTED)
	$(VENV)/bin/ruff check --fix $(LINTED)

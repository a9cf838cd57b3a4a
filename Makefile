# The two commands of the README's quick start.  Each creates .venv if it is
# missing and installs the project into it (the test extra: pytest, ruff, Dask and
# the docs packages), then runs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test docs fuzz lint bench bench-memory clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/balance-lab run

# pytest also builds the wheel (tests/test_wheel.py), runs every example of the docs
# (tests/test_docs.py) and builds the docs site with warnings as errors.
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# The documentation site (MkDocs, Material, mkdocstrings) into site/; warnings are errors.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

# The property tests of tests/test_fuzz.py with the "fuzz" Hypothesis profile: twenty
# times the examples of `make test`, fresh random draws; prints how many ran.
# BALANCE_LAB_JIT=0: thousands of controllers are built, and compiling each one's
# Functions to C (nmpc_rt's take seconds) would be most of the time; the checks are
# of the inputs, which the virtual machine sees the same.
fuzz: $(STAMP)
	BALANCE_LAB_JIT=0 HYPOTHESIS_PROFILE=fuzz $(BIN)/python -m pytest -q tests/test_fuzz.py --hypothesis-show-statistics

bench: $(STAMP)
	$(BIN)/balance-lab bench

# Peak memory of the driver over a 1,000- and a 10,000-trial sweep (about a minute).
bench-memory: $(STAMP)
	$(BIN)/python -m lab.cli.bench_memory

clean:
	rm -rf $(VENV) results site build .pytest_cache

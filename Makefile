# The two commands of the README's quick start.  Each creates .venv if it is
# missing and installs the project into it, then runs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test fuzz lint bench bench-memory clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/balance-lab run

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# The property tests of tests/test_fuzz.py with the "fuzz" Hypothesis profile: twenty
# times the examples of `make test`, fresh random draws; prints how many ran.
fuzz: $(STAMP)
	HYPOTHESIS_PROFILE=fuzz $(BIN)/python -m pytest -q tests/test_fuzz.py --hypothesis-show-statistics

bench: $(STAMP)
	$(BIN)/balance-lab bench

# Peak memory of the driver over a 1,000- and a 10,000-trial sweep (about a minute).
bench-memory: $(STAMP)
	$(BIN)/python benchmarks/sweep_memory.py

clean:
	rm -rf $(VENV) results .pytest_cache

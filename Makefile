# The two commands of the README's quick start.  Each creates .venv if it is
# missing and installs the project into it (the test extra: pytest, ruff, Dask and
# the docs packages), then runs.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test docs lint bench clean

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

bench: $(STAMP)
	$(BIN)/balance-lab bench

clean:
	rm -rf $(VENV) results site build .pytest_cache

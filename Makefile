# Quick start: `make demo` and `make test` both create .venv on first use.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench docs clean-cache clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/mcrl demo --out mcrl-output

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The documentation site (mkdocs, Material theme, API reference from the docstrings) into site/; warnings fail.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

# ruff, then the architecture's import contracts (pyproject.toml, docs/architecture.md).
lint: $(STAMP)
	$(BIN)/ruff check src tests bench examples docs
	$(BIN)/lint-imports

bench: $(STAMP)
	for script in bench/bench_*.py; do $(BIN)/python $$script || exit 1; done

# numba's cache is keyed on each kernel's own file only: clear it after editing a function a kernel calls.
clean-cache:
	find src -name '*.nbi' -delete -o -name '*.nbc' -delete

clean: clean-cache
	rm -rf $(VENV) mcrl-output

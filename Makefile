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

# mcrl's own modules byte-compiled, as `pip install` of a wheel does: an editable install leaves that to the first
# import, which writes nothing where PYTHONDONTWRITEBYTECODE is set (this VM), and every command then compiled
# mcrl's modules again (0.13-0.16 s of each process; docs/benchmarks.md). Stale files are compiled again here.
BYTECODE := $(VENV)/.bytecode
$(BYTECODE): $(STAMP) $(shell find src -name '*.py')
	$(BIN)/python -m compileall -q src
	@touch $(BYTECODE)

demo: $(BYTECODE)
	$(BIN)/mcrl demo --out mcrl-output

test: $(BYTECODE)
	$(BIN)/python -m pytest -q --durations=15

# The documentation site (mkdocs, Material theme, API reference from the docstrings) into site/; warnings fail.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

# ruff, then the architecture's import contracts (pyproject.toml, docs/architecture.md).
lint: $(STAMP)
	$(BIN)/ruff check src tests bench examples docs
	$(BIN)/lint-imports

bench: $(BYTECODE)
	for script in bench/bench_*.py; do $(BIN)/python $$script || exit 1; done

# numba's cache is keyed on each kernel's own file only: clear it after editing a function a kernel calls.
clean-cache:
	find src -name '*.nbi' -delete -o -name '*.nbc' -delete

clean: clean-cache
	rm -rf $(VENV) mcrl-output

# Two commands from a fresh clone: `make demo` (the main job) and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH ?= torch==2.13.0

.PHONY: demo test test-slow lint bench docs install clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# torch first and pinned: a loose requirement would pull a multi-GB CUDA build on a CPU machine;
# on a GPU machine the same line installs the CUDA build of that version.
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH)
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $@

install: $(VENV)/.installed

demo: install
	$(BIN)/gantree demo

test: install
	$(BIN)/python -m pytest -q

# The CLI reference is generated from the CLI (tests/test_cli.py checks it is current).
docs: install
	$(BIN)/python -m gantree.cli_reference > docs/cli.md

test-slow: install
	$(BIN)/python -m pytest -q -m slow

lint: install
	$(BIN)/ruff check gantree tests benchmarks

bench: install
	$(BIN)/python -m pip install --quiet -e '.[bench]'
	$(BIN)/python benchmarks/collect.py

clean:
	rm -rf runs/demo

# Two commands do all set-up on a fresh machine with python3:
#   make run   - create .venv, install, run the main job on the embedded default
#   make test  - same set-up, then lint, type check and the whole test suite
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
RUN_ARGS ?= --trials 3 --out runs/default

.PHONY: run test lint typecheck unit bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev,bench,env]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/apprentice run $(RUN_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check protocols sim_host robots services tests

typecheck: $(STAMP)
	$(BIN)/mypy protocols sim_host robots services

unit: $(STAMP)
	$(BIN)/python -m pytest -q

test: lint typecheck unit

bench: $(STAMP)
	$(BIN)/apprentice bench all

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache

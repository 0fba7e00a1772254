# vfp-suite: the two README commands are `make quickstart` and `make test`.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: install test bench quickstart lint format clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

# torch is pinned and installed first: an unpinned torch pulls a multi-GB CUDA build.
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: install
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

test: install lint
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/pytest -q tests --ignore=tests/benchmarks

bench: install
	$(BIN)/pytest -q tests/benchmarks --benchmark-enable --benchmark-only --benchmark-columns=min,median,mean,rounds

quickstart: install
	$(BIN)/vfp quickstart

clean:
	rm -rf $(VENV) runs .pytest_cache .benchmarks

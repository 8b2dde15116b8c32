PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl

.PHONY: setup test lint demo bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)

# torch first (the CPU wheel on disk); a bare torch requirement resolved first pulls a CUDA build.
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev]"
	touch $@

setup: $(VENV)/.installed

test: setup
	$(BIN)/python -m pytest -q --durations=15 tests

lint: setup
	$(BIN)/ruff check egg_agent envs tests

demo: setup
	$(BIN)/python -m egg_agent demo

bench: setup
	$(BIN)/python -m egg_agent bench

clean:
	rm -rf $(VENV) outputs/*/ multirun

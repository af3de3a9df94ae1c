# Two entry points for a fresh machine (see README):
#   make demo  - create .venv, install durablevs with the simulator extra, run `dvs demo`
#   make test  - create .venv, install durablevs with the dev extra, run ruff, mypy and the test suite
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: venv install install-dev demo test franka-sim bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned: the CPU build on this machine; a range would pull a multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0

install: $(BIN)/python
	$(BIN)/pip install -q -e ".[sim]"

install-dev: $(BIN)/python
	$(BIN)/pip install -q -e ".[dev]"

demo: install
	$(BIN)/dvs demo

test: install-dev
	$(BIN)/ruff check src tests examples
	$(BIN)/mypy
	$(BIN)/python -m pytest -q --durations=15

# the Franka protocol end to end against franky-sim on loopback (exit 1 when a check of issue 17 fails)
franka-sim: install-dev
	$(BIN)/dvs demo --robot franka-sim --json

bench: install
	$(BIN)/dvs bench

clean:
	rm -rf $(VENV) build dist src/*.egg-info dvs-demo

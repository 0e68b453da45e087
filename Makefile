# pushpredict: set-up and main jobs.  `make demo` and `make test` do all set-up
# on a fresh machine (a local .venv with every dependency, the ROS 2 wheels and
# the project's interface package) and then run.  Re-running is quick: each
# step has a stamp file and runs again only when its inputs change.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMPS := $(VENV)/.stamps

# ROS 2 discovery must stay on this machine; each run gets its own domain.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
ROS_DOMAIN_ID ?= $(shell echo $$(( $$$$ % 90 + 5 )))
export ROS_DOMAIN_ID
export PYTHONDONTWRITEBYTECODE := 1
export MPLBACKEND := Agg

.PHONY: setup test demo lint deadcode bench experiment-quick clean help

help:
	@echo "make demo   - set up, then run the main job end to end on the simulated rig (out/demo/)"
	@echo "make test   - set up, then run the test suite"
	@echo "make lint   - ruff and mypy"
	@echo "make deadcode - vulture: code nothing uses (certain findings only; --min-confidence 60 lists candidates)"
	@echo "make bench  - run the benchmarks in bench/"

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip setuptools wheel

$(STAMPS)/install: pyproject.toml | $(BIN)/python
	@mkdir -p $(STAMPS)
	$(BIN)/python -m pip install --quiet -e ".[sim,ros,dist,dev]"
	@touch $@

ROS_VENV_STAMP := $(STAMPS)/install
include docs/dev/makefile-ros.mk

setup: $(STAMPS)/install $(ROS_IFACE_STAMP)

# two workers (CI has 2 cores; many tests wait on subprocesses and ROS); a file's tests stay on one
# worker, so module fixtures (the smoke experiment run) are built once; each worker is its own
# process, hence its own per-run ROS_DOMAIN_ID (tests/pushpredict_ros/conftest.py)
test: setup
	$(BIN)/python -m pytest -q -x -n 2 --dist loadfile --durations=15 tests

lint: setup
	$(BIN)/ruff check pushpredict pushpredict_core pushpredict_data pushpredict_ros rig_sim tests bench
	$(BIN)/mypy pushpredict pushpredict_core pushpredict_data pushpredict_ros rig_sim

deadcode: setup
	$(BIN)/vulture pushpredict pushpredict_core pushpredict_data pushpredict_ros rig_sim --min-confidence 80

demo: setup
	$(BIN)/python -m pushpredict.demo --out out/demo

bench: setup
	@for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf build out .pytest_cache .mypy_cache .ruff_cache

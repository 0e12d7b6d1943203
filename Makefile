# FlowS: `make help` lists the targets.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
FLOWS := $(VENV)/bin/flows
DEMO_DIR ?= runs/demo
# pytest-xdist workers of `make test`, one thread each (0: in this process); a test module stays on one
# worker (--dist loadfile), so its module-scoped fixtures are built once
TEST_WORKERS ?= 2

.DEFAULT_GOAL := help
.PHONY: help setup demo test bench paper paper-shrunk lint proto

help: ## list the targets
	@grep -E '^[a-zA-Z_-]+:.*?## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*?## "}; {printf "  %-13s %s\n", $$1, $$2}'

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# CPU build of torch unless an NVIDIA GPU is present (a plain `torch` request pulls a CUDA build).
	@if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; then \
		$(PY) -m pip install -q torch; \
	else \
		$(PY) -m pip install -q torch==2.13.0; \
	fi
	$(PY) -m pip install -q -e '.[dev]'
	@touch $@

setup: $(VENV)/.installed ## create .venv and install flows with its dev tools

demo: setup ## synthesise scenes, prep, train the demo config, validate against a baseline
	$(PY) -m flows.demo --out $(DEMO_DIR)

test: setup ## check the import layers (import-linter, pyproject.toml), then run the test suite (CPU; TEST_WORKERS processes)
	$(VENV)/bin/lint-imports
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

bench: setup ## run the benchmarks under bench/ except paper.py (figures in bench/results/)
	@for b in bench/*.py; do [ "$$b" = bench/paper.py ] && continue; echo "== $$b"; $(PY) $$b || exit 1; done

paper: setup ## the synthetic reproduction of the paper's ablations (about an hour on 2 free cores)
	$(PY) bench/paper.py

paper-shrunk: setup ## a shrunk pass of bench/paper.py (minutes; far too small to decide the claims)
	$(PY) bench/paper.py --budget-scale 0.2 --seeds 1

lint: setup ## ruff check and the import layers
	$(VENV)/bin/ruff check src data_prep tests bench
	$(VENV)/bin/lint-imports

proto: setup ## regenerate data_prep/proto/*_pb2.py from the .proto files
	$(PY) -m grpc_tools.protoc -I . --python_out=. --pyi_out=. data_prep/proto/map.proto data_prep/proto/scenario.proto data_prep/proto/motion_submission.proto

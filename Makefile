# sdp-service developer commands. `make help` lists them.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DATA_DIR ?= ./sdp-data

.PHONY: help venv test lint typecheck pytest demo demo-stop tables tables-quick bench clean system-deps

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-12s %s\n", $$1, $$2}'

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# torch first, pinned, so that pip takes the CPU wheel on disk instead of a multi-GB CUDA build.
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)  ## create .venv and install the package with dev extras

system-deps:  ## headless chromium + chromedriver for the dashboard browser test (Debian, needs root)
	@command -v chromium >/dev/null && command -v chromedriver >/dev/null || \
	  (command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ] && \
	   (apt-get update -qq; DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null) \
	   || echo "chromium not installed: the browser tests will be skipped (and fail under CI=true)")

lint: $(STAMP)  ## ruff lint + format check
	$(BIN)/ruff check sdp service workers tests benchmarks examples scripts
	$(BIN)/ruff format --check sdp service workers tests benchmarks examples scripts

typecheck: $(STAMP)  ## mypy on service/ and workers/
	$(BIN)/mypy service workers

# Two pytest processes, a test file each at a time: most of the suite's time is spent waiting for
# servers, workers and robosuite to start, which overlaps well even on 2 cores. Every test already
# has its own PostgreSQL schema, Redis queue, ports and temp dirs. PYTEST_WORKERS=0 runs serially.
PYTEST_WORKERS ?= 2
pytest: $(STAMP)
	$(BIN)/pytest $(if $(filter 0,$(PYTEST_WORKERS)),,-n $(PYTEST_WORKERS) --dist loadfile) $(PYTEST_ARGS)

test: $(STAMP) system-deps lint typecheck pytest  ## set up .venv and run lint, mypy and the whole test suite

demo: $(STAMP)  ## the end-to-end demo: demos, sdp serve, lift -> can -> bread; leaves the server running
	$(BIN)/python scripts/demo.py --data-dir $(DATA_DIR)

demo-stop: $(STAMP)  ## stop the server that `make demo` left running
	$(BIN)/python scripts/demo.py --stop --data-dir $(DATA_DIR)

tables: $(STAMP)  ## the paper's tables (hours of CPU; resumable): docs/results.md
	$(BIN)/python benchmarks/paper_tables.py $(TABLES_ARGS)

tables-quick: $(STAMP)  ## smoke test of the tables harness (a few minutes), into ./paper-work/quick
	$(BIN)/python benchmarks/paper_tables.py --quick --out paper-work/quick

bench: $(STAMP)  ## the speed benchmarks (tables printed, JSON in benchmarks/results/)
	$(BIN)/python benchmarks/moe_dispatch.py
	$(BIN)/python benchmarks/train_throughput.py
	$(BIN)/python benchmarks/serving.py
	$(BIN)/python benchmarks/dashboard.py
	$(BIN)/python benchmarks/rollouts.py

clean:  ## remove caches (keeps .venv and data)
	rm -rf .pytest_cache .ruff_cache .mypy_cache

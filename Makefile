# Two commands on a fresh machine:  `make run` (set up + pipeline, default profile)  and  `make test`.
PYTHON ?= python3.11
VENV   ?= .venv
BIN     = $(VENV)/bin
PROFILE ?= default
export PATH := $(abspath $(BIN)):$(PATH)

.PHONY: setup run test lint smoke ui bench clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'
	touch $@

setup: $(BIN)/.installed

run: setup  ## render the profile into params.yaml and run the whole pipeline
	$(BIN)/python -m trajdiff.infra.config use $(PROFILE)
	$(BIN)/python -m trajdiff.estimate || echo "(no time estimate: the calibration failed; the pipeline runs anyway)"
	TRAJDIFF_PIPELINE_ID=$(PROFILE)-$$(date +%Y%m%d-%H%M%S) $(BIN)/dvc repro
	$(BIN)/python -m trajdiff.infra.tracking  # wait until every stage run is in MLflow (the stages log deferred)

lint: setup  ## ruff: lint and format check (line length 120)
	$(BIN)/ruff check src stages tests benchmarks .ci
	$(BIN)/ruff format --check src stages tests benchmarks .ci

smoke:
	$(MAKE) run PROFILE=smoke

test: setup  ## the whole test suite
	$(BIN)/python -m pytest -q

ui: setup  ## the MLflow UI over the project's store
	$(BIN)/python -m trajdiff.infra.tracking
	$(BIN)/mlflow ui --backend-store-uri sqlite:///$(abspath mlflow.db) --host 127.0.0.1 --port 5000

bench: setup
	$(BIN)/python benchmarks/solve_speed.py
	$(BIN)/python benchmarks/train_step.py

.PHONY: readme
readme: setup  ## rewrite the README's headline tables from reports/summary.json, its record line from dvc.lock
	$(BIN)/python -m trajdiff.report.headline --readme README.md
	$(BIN)/python -m trajdiff.report.record --readme README.md

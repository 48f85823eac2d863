# NIVA-Sim make targets. `make help` lists them. Every target that runs code depends on the virtual
# environment, which `make setup` creates on first use (so a fresh clone needs only `make test` or `make eval-val`).
SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
PY := $(VENV)/bin/python
NIVA := $(PY) -m niva.cli
# A CUDA user swaps this one line, e.g. make setup TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"
TORCH_SPEC ?= torch==2.13.0
STAMP := $(VENV)/.installed

# Job variables (see README). Empty means "the embedded default".
WOMD ?=
DATA ?= data/synth
POLICIES ?=
POLICY ?= constant-velocity
CONFIG ?= 2024
ROLLOUTS ?= 32
WORKERS ?= 2
MAX_SCENARIOS ?=
ENGINE ?=
OUT ?=
CHECKPOINT ?=
PROFILE ?= quick
# Executor (README "Running on a cluster"): EXECUTOR=dask SCHEDULER=tcp://host:8786 (or local:N); RESOURCES=GPU=1
# for the rollout tasks, SCORING_RESOURCES=CPU=1 for the scoring tasks.
EXECUTOR ?= local
SCHEDULER ?=
RESOURCES ?=
SCORING_RESOURCES ?=

.PHONY: help setup test lint data eval-val submit-test train bench-rollout bench-metrics bench-synth \
        ablation-neighbors ablation-data-ratio ablation-blocks ablations clean

help:
	@echo "NIVA-Sim targets:"
	@echo "  make setup            create $(VENV) and install the pinned stack (TORCH_SPEC=... for CUDA)"
	@echo "  make test             the test suite (creates the venv if missing)"
	@echo "  make lint             ruff check of niva, tests and bench (rules in pyproject.toml; CI runs it first)"
	@echo "  make data             generate the default synthetic WOMD-format data set into $(DATA)"
	@echo "  make eval-val         roll out every policy on validation, score (official WOSAC 2024), tabulate"
	@echo "  make submit-test      roll out POLICY on the test split and write a validated archive in submissions/"
	@echo "  make train            train NIVA on the default synthetic data (CPU profile) -> models/niva_cpu.pt"
	@echo "  make bench-rollout    sampler speed benchmark -> reports/bench/rollout.json"
	@echo "  make bench-metrics    fast vs official metric engine benchmark -> reports/bench/metrics.json"
	@echo "  make bench-synth      synthetic data plausibility (official features on the log) -> reports/bench/synth_plausibility.json"
	@echo "  make ablation-neighbors | ablation-data-ratio | ablation-blocks | ablations"
	@echo "  make bench-scale      executor scaling: local vs Dask 1 / 2 workers + a 44,920-scenario projection -> reports/bench/scale.json (QUICK=1: smoke run)"
	@echo "  make control-study    intention / style control vs the synthetic ground truth -> reports/control/ (QUICK=1: smoke run)"
	@echo "Variables: WOMD=DIR POLICIES=a,b POLICY=name CONFIG=2024|2025|path ROLLOUTS=32 WORKERS=n"
	@echo "           MAX_SCENARIOS=n ENGINE=official|fast|both OUT=DIR CHECKPOINT=path PROFILE=quick|standard|paper"
	@echo "           EXECUTOR=local|dask SCHEDULER=tcp://host:8786|local:N RESOURCES=GPU=1 SCORING_RESOURCES=CPU=1"

$(STAMP): requirements.txt pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade "pip>=23.2" 2>/dev/null || true
	$(PY) -m pip install -q $(TORCH_SPEC)
	$(PY) -m pip install -q -r requirements.txt
	$(PY) -m pip install -q --no-deps tf-keras==2.21.0 waymo-open-dataset-tf-2-12-0==1.6.7
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	@touch $@

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

lint: $(STAMP)
	$(PY) -m ruff check niva tests bench

# Optional arguments shared by the jobs; empty variables add nothing.
EXEC_ARGS = --executor $(EXECUTOR) $(if $(SCHEDULER),--scheduler $(SCHEDULER)) \
            $(if $(RESOURCES),--resources $(RESOURCES)) $(if $(SCORING_RESOURCES),--scoring-resources $(SCORING_RESOURCES))
JOB_ARGS = $(if $(WOMD),--womd $(WOMD)) --config $(CONFIG) \
           --rollouts $(ROLLOUTS) --workers $(WORKERS) $(if $(MAX_SCENARIOS),--max-scenarios $(MAX_SCENARIOS)) \
           $(if $(ENGINE),--engine $(ENGINE)) $(if $(OUT),--out $(OUT)) $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT)) \
           $(EXEC_ARGS)

data: $(STAMP)
	$(NIVA) synth --out $(DATA) --profile default --workers $(WORKERS)

eval-val: $(STAMP)
	$(NIVA) eval-val $(JOB_ARGS) $(if $(POLICIES),--policies $(POLICIES))

submit-test: $(STAMP)
	$(NIVA) submit-test --policy $(POLICY) $(JOB_ARGS)

# Reproduces the shipped default checkpoint models/niva_cpu.pt (+ .provenance.json) from scratch; with WOMD= or
# OUT= it trains into OUT (default checkpoints/niva_cpu/) and leaves the shipped file alone.
EXPORT ?= $(if $(or $(WOMD),$(OUT)),,models/niva_cpu.pt)
train: $(STAMP)
	$(NIVA) train --profile cpu $(if $(WOMD),--womd $(WOMD)) $(if $(OUT),--out $(OUT)) $(if $(EXPORT),--export $(EXPORT))

bench-rollout: $(STAMP)
	$(PY) bench/bench_rollout.py

bench-metrics: $(STAMP)
	$(PY) bench/bench_metrics.py

bench-synth: $(STAMP)
	$(PY) bench/synth_plausibility.py $(if $(wildcard $(DATA)/validation),--data $(DATA)) --workers $(WORKERS)

ablation-neighbors: $(STAMP)
	$(NIVA) ablation bench/ablations/neighbors.yaml --profile $(PROFILE) $(EXEC_ARGS)

ablation-data-ratio: $(STAMP)
	$(NIVA) ablation bench/ablations/data_ratio.yaml --profile $(PROFILE) $(EXEC_ARGS)

ablation-blocks: $(STAMP)
	$(NIVA) ablation bench/ablations/blocks.yaml --profile $(PROFILE) $(EXEC_ARGS)

# data ratio first: with PROFILE=standard its small models train beside the seed-1 default model that all three
# jobs share (the other two then find it cached)
ablations: ablation-data-ratio ablation-neighbors ablation-blocks

# Executor scaling (README "Running on a cluster"): local pools vs Dask local:1 / local:2 on WOMD-sized synthetic
# scenes, one run, plus the projection model; QUICK=1 is a smoke run (-> reports/bench/scale-quick.json).
.PHONY: bench-scale
bench-scale: $(STAMP)
	$(PY) bench/scale.py $(if $(QUICK),--quick) --workers $(WORKERS)

# Controllability study (README "Controllability study"): resumable, cached under OUT/cache/. QUICK=1 is a smoke
# run; MAX_SCENARIOS=n / CHECKPOINT=path / OUT=dir size or redirect it.
.PHONY: control-study
control-study: $(STAMP)
	$(NIVA) control-study $(if $(QUICK),--quick) $(if $(MAX_SCENARIOS),--max-scenarios $(MAX_SCENARIOS)) \
	  $(if $(CHECKPOINT),--checkpoint $(CHECKPOINT)) $(if $(OUT),--out $(OUT)) $(if $(WOMD),--data $(WOMD))

clean:
	rm -rf reports/eval-val submissions/*.tar.gz .pytest_cache

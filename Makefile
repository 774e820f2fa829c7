# Two commands do all the set-up on a fresh Debian machine with Python 3.11:
#   make run    the main job (config/config.yaml, the demo) and its report
#   make test   the test suite
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
BIN := $(abspath $(VENV))/bin
STAMP := $(VENV)/.clothreg-installed
CONFIG ?= config/config.yaml
CORES ?= all
# GPUs here (0 without nvidia-smi): `--resources gpu=N` keeps two GPU jobs off one GPU,
# and the workflow reads the same count (CLOTHREG_GPUS) for `device: auto`.
ifndef GPUS
GPUS := $(shell nvidia-smi -L 2>/dev/null | grep -c '^GPU ')
endif
export CLOTHREG_GPUS := $(GPUS)
SYSTEM_PACKAGES := libosmesa6 libusb-1.0-0
export PYOPENGL_PLATFORM ?= osmesa
export PATH := $(BIN):$(PATH)

.PHONY: run test test-slurm bench bench-gpu lint dryrun report venv sysdeps

run: venv
	$(BIN)/snakemake --cores $(CORES) --resources gpu=$(GPUS) --configfile $(CONFIG)
	$(MAKE) --no-print-directory report CONFIG=$(CONFIG)

report: venv
	@run=$$($(BIN)/python -c "import yaml,sys; print(yaml.safe_load(open('$(CONFIG)'))['run'])"); \
	mkdir -p reports/$$run; \
	$(BIN)/snakemake --cores 1 --configfile $(CONFIG) --report reports/$$run/report.html

test: venv
	$(BIN)/python -m pytest

# Whole-workflow runs of the smoke config: reproducibility, kill + resume, and the
# slurm profile on a one-node SLURM cluster on localhost (installed as root when missing).
# E2E_CASE=tiny: a tiny ingested sequence instead of the smoke config (minutes less).
E2E_CASE ?= smoke
test-slurm: venv
	CLOTHREG_E2E=1 CLOTHREG_E2E_CASE=$(E2E_CASE) $(BIN)/python -m pytest tests/test_slurm.py

bench: venv
	$(BIN)/python -m benchmarks

# The paper scale on one GPU (<= 8 min): benchmarks/results/gpu.{json,md}; stops in one
# line without a GPU (`python -m benchmarks.gpu --device cpu` for the CPU figures).
bench-gpu: venv
	$(BIN)/python -m benchmarks.gpu

lint: venv
	$(BIN)/ruff check .
	for c in config/*.yaml; do $(BIN)/snakemake --lint --configfile $$c || exit 1; done

dryrun: venv
	for c in config/*.yaml; do $(BIN)/snakemake -n -q --configfile $$c || exit 1; done

venv: sysdeps $(STAMP)

# torch first, and only when absent: a CPU build here, while a user's own CUDA torch
# is kept (use VENV=/path/to/your/env to install into an existing environment).
# pyrender without its pins (PyOpenGL 3.1.0, networkx 2.2 break on Python 3.11); its
# real needs are in pyproject.toml.
$(STAMP): pyproject.toml requirements/constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install torch==2.13.0
	$(BIN)/python -m pip install -c requirements/constraints.txt -e ".[dev]"
	$(BIN)/python -m pip install --no-deps pyrender==0.1.45
	touch $(STAMP)

sysdeps:
	@missing=$$(for p in $(SYSTEM_PACKAGES); do dpkg-query -W -f='$${Status}' $$p 2>/dev/null \
	    | grep -q "install ok installed" || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $$missing; \
	  else \
	    echo "clothreg needs Debian packages: run  sudo apt-get install -y $$missing"; exit 1; \
	  fi; \
	fi

# chronodreamer-jax: every target installs the virtual environment first when it is missing.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# MuJoCo/MJX kinematics slow down exponentially with chain depth on the CPU without this flag.
export XLA_FLAGS ?= --xla_cpu_use_fusion_emitters=false
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: install test demo data tokens train plan bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --durations=15 tests

demo: $(STAMP)
	$(PY) -m experiments.demo

data: $(STAMP)
	$(PY) -m data_gen --config demo --out data/dreamerbench

tokens: $(STAMP)
	$(PY) -m experiments.make_tokens --data data/dreamerbench

train: $(STAMP)
	$(PY) -m experiments.train --config demo

plan: $(STAMP)
	$(PY) -m experiments.plan --config demo

bench: $(STAMP)
	$(PY) -m bench.bench_splat

clean:
	rm -rf $(VENV) runs .pytest_cache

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

.PHONY: install test demo data tokenizer tokens train plan bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist worksteal --durations=15 tests

demo: $(STAMP)
	$(PY) -m experiments.demo

DATA ?= data/dreamerbench
TOKENIZER_RUN ?= runs/tokenizer_small
WM_RUN ?= runs/train_demo

# The dataset; its token files too once a tokenizer has been trained (make tokens trains one).
data: $(STAMP)
	$(PY) -m data_gen --config demo --out $(DATA)
	@if [ -d $(TOKENIZER_RUN)/checkpoints ]; then \
		$(PY) -m experiments.make_tokens --data $(DATA) --tokenizer $(TOKENIZER_RUN); \
	else echo "no tokenizer at $(TOKENIZER_RUN) yet: 'make tokens' trains one and writes the token files"; fi

tokenizer: $(STAMP)
	@test -d $(DATA) || $(MAKE) data
	$(PY) -m experiments.train_tokenizer --config small --out $(TOKENIZER_RUN) \
		--set data.source=dataset --set data.root=$(DATA)

tokens: $(STAMP)
	@test -d $(DATA) || $(MAKE) data
	@test -d $(TOKENIZER_RUN)/checkpoints || $(MAKE) tokenizer
	$(PY) -m experiments.make_tokens --data $(DATA) --tokenizer $(TOKENIZER_RUN)

train: tokens
	$(PY) -m experiments.train --config demo --set data.root=$(DATA) --out $(WM_RUN)
	$(PY) -m experiments.eval --checkpoint $(WM_RUN) --tokenizer $(TOKENIZER_RUN)

plan: $(STAMP)
	@test -d $(WM_RUN)/checkpoints || $(MAKE) train
	$(PY) -m experiments.plan --checkpoint $(WM_RUN) --tokenizer $(TOKENIZER_RUN)

# CPU benchmarks; each prints a table and writes JSON under runs/bench/.
bench: $(STAMP)
	$(PY) -m bench.bench_splat --batches 1,64 --out runs/bench/splat_cpu.json
	$(PY) -m bench.bench_sim --out runs/bench/sim_cpu.json
	$(PY) -m bench.bench_world_model --config tiny --out runs/bench/world_model_tiny_cpu.json

clean:
	rm -rf $(VENV) runs .pytest_cache .jax_cache

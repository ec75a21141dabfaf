# Two commands on a fresh machine: `make demo` (the main job) and `make test` (the suite CI runs).
# Each creates the virtual environment and installs what it needs on first use.
# The environment lives outside the tree (one per checkout, under ~/.cache/coneracer/): installed
# packages carry code this project must not have in its tree (python-can ships a multicast bus
# interface; this network forbids multicast). `make venv-path` prints where; VENV=... overrides.
PYTHON ?= python3
VENV ?= $(HOME)/.cache/coneracer/venv-$(shell printf '%s' "$(CURDIR)" | cksum | cut -d' ' -f1)
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-run
STAMP_DEV := $(VENV)/.installed-dev

.PHONY: demo test test-fast bench model clean venv-path

$(PY):
	$(PYTHON) -m venv $(VENV)

# the demo needs the car and the HIL only; the tests also need the trainer (torch, CPU build)
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[hil]'
	touch $@

$(STAMP_DEV): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,train]'
	touch $@ $(STAMP)

demo: $(STAMP)
	@mkdir -p out
	$(VENV)/bin/coneracer demo

test: $(STAMP_DEV)
	$(PY) -m pytest

test-fast: $(STAMP_DEV)
	$(PY) -m pytest -m "not slow"

bench: $(STAMP_DEV)
	$(PY) bench/world.py

# The shipped model from scratch (docs/results/training.md): its two training runs at
# once, one core each, then the selection of their snapshots on validation tracks (2 jobs), then the
# planner it drives under (trained under map-pursuit/2, it drives under /4). About 55 min on a
# 2-core machine. RUNS=... puts the run folders elsewhere; MODEL=... the model.
RUNS ?= runs
MODEL ?= models/rc-1-10.onnx
model: $(STAMP_DEV)
	@mkdir -p $(RUNS)
	OMP_NUM_THREADS=1 $(VENV)/bin/coneracer train --config default --set env.encoder=boundary/4 \
	  --steps 600000 --out $(RUNS)/m1 --no-progress > $(RUNS)/m1.log 2>&1 & a=$$!; \
	OMP_NUM_THREADS=1 $(VENV)/bin/coneracer train --config default --set env.encoder=boundary/4 \
	  --set env.tracks=hard+tight+twisty --steps 600000 --out $(RUNS)/m2 --no-progress > $(RUNS)/m2.log 2>&1 & b=$$!; \
	wait $$a && wait $$b || { echo "a training run failed: see $(RUNS)/m1.log, $(RUNS)/m2.log"; exit 1; }
	$(VENV)/bin/coneracer select $(RUNS)/m1 $(RUNS)/m2 --from-step 300000 --every 2 --ensemble 5 --jobs 2 \
	  --tracks generated:hard:20@50000 generated:tight:10@50000 generated:twisty:10@50000 --out $(MODEL)
	$(VENV)/bin/coneracer export $(MODEL) --planner map-pursuit/4 --out $(MODEL)

venv-path:
	@echo $(VENV)

clean:
	rm -rf $(VENV) out .pytest_cache

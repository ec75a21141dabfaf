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

.PHONY: demo test test-fast bench clean venv-path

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

venv-path:
	@echo $(VENV)

clean:
	rm -rf $(VENV) out .pytest_cache

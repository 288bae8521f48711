# Parkwise: `make test` and `make run` set up everything they need on a fresh machine.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
CORE   := shared gateway services/bus services/parking services/tracking services/simulator services/sites services/runtime.py services/replay services/zenoh_config.py services/api

.PHONY: setup lint test test-fast run bench clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

setup: $(STAMP) var/traces/.stamp

# the demo traces (uab-campus and a 2,000-spot grid), generated once, deterministically
var/traces/.stamp: $(STAMP) services/replay/demo.py
	$(PY) -m services.replay.demo
	@touch $@

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy $(CORE)

test: lint
	$(VENV)/bin/pytest -q

test-fast: setup
	$(VENV)/bin/pytest -q -m "not slow"

run: setup
	$(VENV)/bin/parkwise run

bench: setup
	$(VENV)/bin/parkwise bench speed
	$(VENV)/bin/parkwise bench accuracy

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache results

# Parkwise: `make test` and `make run` set up everything they need on a fresh machine.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
CORE   := shared gateway services field bench

# the web clients: npm libraries from web/package-lock.json, built into web/dist
WEB_DEPS  := web/node_modules/.installed-stamp
WEB_BUILD := web/dist/.built-stamp
WEB_SRC   := web/build.mjs $(shell find web/src 2>/dev/null)
CHROMIUM  ?= /usr/bin/chromium

.PHONY: setup lint test test-fast run bench clean web browser clean-web

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

setup: $(STAMP) var/traces/.stamp web browser

$(WEB_DEPS): web/package.json web/package-lock.json
	cd web && npm ci --no-audit --no-fund
	@touch $(WEB_DEPS)

$(WEB_BUILD): $(WEB_DEPS) $(WEB_SRC)
	cd web && node build.mjs
	@touch $(WEB_BUILD)

web: $(WEB_BUILD)

# Debian's chromium for the browser tests (tests/web), installed once when it is missing;
# Playwright's own browser downloads are never used
browser:
	@test -x $(CHROMIUM) || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium; \
	  else \
	    echo "chromium is missing: sudo apt-get install chromium (tests/web needs it)"; \
	  fi; }

# the demo traces (uab-campus and a 2,000-spot grid), generated once, deterministically
var/traces/.stamp: $(STAMP) field/replay/demo.py
	$(PY) -m field.replay.demo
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

clean-web:
	rm -rf web/node_modules web/dist

# Parkwise: `make test` and `make run` set up everything they need on a fresh machine.
PYTHON ?= python3.11
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
CORE   := shared gateway services field bench

# the locked dependencies (`make lock` writes them from pyproject.toml): requirements/dev.txt
# for the venvs (runtime, bench and dev extras), requirements/runtime.txt for the image;
# one universal lock for Python 3.11 to 3.13, installed by uv (from PyPI, into .tools)
UV_VERSION := 0.13.15
TOOLS      := .tools
UV         := $(TOOLS)/bin/uv
LOCK       := requirements/dev.txt
LOCK_FLAGS := --universal --fork-strategy fewest --python-version 3.11 --quiet

# the other supported Pythons the machine has (on PATH or under pyenv); `make test` runs
# the unit tests on each of them in .venv-<version>
find_python = $(shell for p in $$(command -v python$(1)) $(wildcard $(HOME)/.pyenv/versions/$(1).*/bin/python$(1)); do "$$p" -c '' 2>/dev/null && { echo "$$p"; break; }; done)
OTHER_VERSIONS := 3.12 3.13
OTHER_PYTHONS  := $(foreach v,$(OTHER_VERSIONS),$(if $(call find_python,$(v)),$(v)))

# make test, make check and CI run Hypothesis derandomized (tests/conftest.py)
export HYPOTHESIS_PROFILE ?= ci
PYTEST := pytest -q -p no:cacheprovider
# the unit tests share nothing but the CPU: one worker per core of this 2-core machine
UNIT   := -m unit -n 2 --dist worksteal

# the web clients: npm libraries from web/package-lock.json, built into web/dist
WEB_DEPS  := web/node_modules/.installed-stamp
WEB_BUILD := web/dist/.built-stamp
WEB_SRC   := web/build.mjs $(shell find web/src 2>/dev/null)
CHROMIUM  ?= /usr/bin/chromium

.PHONY: setup lint check test test-all test-fast test-pythons lock run bench clean web browser clean-web

$(UV):
	$(PYTHON) -m venv $(TOOLS)
	$(TOOLS)/bin/pip install --quiet uv==$(UV_VERSION)

# exactly the lock, compiled to bytecode at install as pip does (the first start of each
# service would otherwise compile it, slowly and all at once), then the project itself
$(STAMP): $(LOCK) pyproject.toml | $(UV)
	@test -x $(PY) || $(UV) venv --quiet --python $(PYTHON) $(VENV)
	$(UV) pip sync --quiet --compile-bytecode --python $(PY) $(LOCK)
	$(UV) pip install --quiet --python $(PY) --no-deps -e .
	@touch $(STAMP)

.venv-%/.installed-stamp: $(LOCK) pyproject.toml | $(UV)
	@test -x .venv-$*/bin/python || $(UV) venv --quiet --python "$(call find_python,$*)" .venv-$*
	$(UV) pip sync --quiet --compile-bytecode --python .venv-$*/bin/python $(LOCK)
	$(UV) pip install --quiet --python .venv-$*/bin/python --no-deps -e .
	@touch $@

lock: | $(UV)
	$(UV) pip compile pyproject.toml $(LOCK_FLAGS) --extra dev -o requirements/dev.txt
	$(UV) pip compile pyproject.toml $(LOCK_FLAGS) -c requirements/dev.txt -o requirements/runtime.txt

setup: $(STAMP) var/traces/.stamp web browser

$(WEB_DEPS): web/package.json web/package-lock.json
	cd web && npm ci --no-audit --no-fund
	@touch $(WEB_DEPS)

$(WEB_BUILD): $(WEB_DEPS) $(WEB_SRC)
	cd web && node build.mjs
	@touch $(WEB_BUILD)

web: $(WEB_BUILD)

# Debian's chromium for the browser tests (tests/web), installed once when it is missing;
# Playwright's own browser downloads are never used; apt waits for a lock another install holds
APT := DEBIAN_FRONTEND=noninteractive apt-get -q -o DPkg::Lock::Timeout=600
browser:
	@test -x $(CHROMIUM) || { \
	  if [ "$$(id -u)" = 0 ]; then \
	    $(APT) update && $(APT) install -y chromium; \
	  else \
	    echo "chromium is missing: sudo apt-get install chromium (tests/web needs it)"; \
	  fi; }

# the demo traces (uab-campus and a 2,000-spot grid), generated once, deterministically
var/traces/.stamp: $(STAMP) field/replay/demo.py
	$(PY) -m field.replay.demo
	@touch $@

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy $(CORE)

# the inner loop: lint, types and the unit tests (no processes, servers, browser or
# database server; tests/conftest.py marks them by where they live)
check: lint
	$(VENV)/bin/$(PYTEST) $(UNIT)

# everything on Python 3.11 (what CI runs)
test: lint setup
	$(VENV)/bin/$(PYTEST) $(UNIT) --durations=10
	$(VENV)/bin/$(PYTEST) -m integration --durations=15

# and the unit tests on the other versions the machine has: about 6 minutes more here,
# which would take CI past its 15 until the suite is cheaper
test-all: test
	@$(MAKE) --no-print-directory test-pythons

test-pythons: $(foreach v,$(OTHER_PYTHONS),.venv-$(v)/.installed-stamp)
	@$(if $(OTHER_PYTHONS),,echo "no other Python of $(OTHER_VERSIONS) on this machine")
	@set -e; for v in $(OTHER_PYTHONS); do \
	  echo "unit tests on Python $$v"; .venv-$$v/bin/$(PYTEST) $(UNIT); done

test-fast: setup
	$(VENV)/bin/$(PYTEST) -m "not slow"

run: setup
	$(VENV)/bin/parkwise run

bench: setup
	$(VENV)/bin/parkwise bench speed
	$(VENV)/bin/parkwise bench accuracy

clean:
	rm -rf $(VENV) .venv-* $(TOOLS) .pytest_cache .mypy_cache .ruff_cache results

clean-web:
	rm -rf web/node_modules web/dist

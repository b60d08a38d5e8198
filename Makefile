# Two commands for a fresh machine: `make demo` (the main job) and `make test` (the tests).
# Both create or reuse .venv; torch==2.13.0 (CPU) is installed first unless a torch is present.
# On a fresh Debian machine they also install the system packages they need (python3-venv;
# chromium for the dashboard test) when run as root; otherwise they say what to run.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
TORCH  ?= torch==2.13.0
# GPU users: make TORCH_INDEX=https://download.pytorch.org/whl/cu124 TORCH=torch test
TORCH_INDEX ?=
# the browser the dashboard test drives (tests/test_dashboard.py reads the same variable)
FMGUARD_CHROMIUM ?= /usr/bin/chromium
APT_GET := DEBIAN_FRONTEND=noninteractive apt-get

.PHONY: setup sysdeps browser demo test test-fast test-integration lint clean

# $(call apt,PACKAGE,WHAT): as root, apt-get install PACKAGE; otherwise one line saying what
# to run (the caller decides whether that is fatal)
apt = if [ "$$(id -u)" = 0 ]; then \
	  echo "make: installing $(1) ($(2))"; \
	  $(APT_GET) update -qq && $(APT_GET) install -y -qq $(1) >/dev/null; \
	else \
	  echo "make: $(2) needs Debian's $(1), and this is not root: run 'sudo apt-get update && sudo apt-get install -y $(1)'"; \
	  false; \
	fi

# the virtual environment needs Python's venv and ensurepip (Debian: python3-venv)
sysdeps:
	@test -x $(PY) || $(PYTHON) -c "import ensurepip, venv" 2>/dev/null \
	  || { $(call apt,python3-venv,the virtual environment); }

# Chromium for tests/test_dashboard.py; without it (and not root) the test fails with a line
# saying how to install it, the other tests still run
browser:
	@test -x "$(FMGUARD_CHROMIUM)" || { $(call apt,chromium,the dashboard test); } || true

$(VENV)/.installed: pyproject.toml | sysdeps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PIP) install -q $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX)) "$(TORCH)"
	$(PIP) install -q -e ".[test]"
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(VENV)/bin/fmguard demo

# fast deterministic tier (tests/unit: engine, payloads, simulators, doctests; no bus, no
# threads, no subprocess): under 30 s on a 2-core CPU; its long Monte Carlo and hour-long
# runs (marked slow) run with the integration tier
test-fast: setup
	$(PY) -m pytest -q tests/unit -m "not slow"

# everything else: Zenoh, subprocesses, the service, the dashboard in Chromium, end to end
test-integration: setup browser
	$(PY) -m pytest -q tests --ignore=tests/unit
	$(PY) -m pytest -q tests/unit -m slow

test: test-fast test-integration

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

clean:
	rm -rf $(VENV) demo-out results bench-out

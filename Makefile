# Two commands do all the set-up on a fresh machine (Python 3.11 + package registry):
#   make demo   simulate a short sequence with a hidden effect, run, evaluate, diagnose
#   make test   run the test suite
# Both create/refresh the project-local virtualenv .venv first.
PY ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean venv browser

$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null 2>&1 || { echo "need $(PY) on PATH (or: make PY=python3 ...)"; exit 1; }
	@test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e ".[test]"
	@touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/vio demo --out demo_out

# headless Chromium for the report's browser test (tests/test_report.py); installed from the
# system's apt when missing and possible, otherwise that test skips (fails with VIO_REQUIRE_BROWSER=1)
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	  { command -v apt-get >/dev/null 2>&1 && apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } || \
	  echo "chromium not installed (needs apt-get as root): the report's browser test will skip"

test: $(STAMP) browser
	$(VENV)/bin/python -m pytest -q -n 2 tests

bench: $(STAMP)
	$(VENV)/bin/python bench/run_all.py

clean:
	rm -rf $(VENV) demo_out .pytest_cache

# The two entry points of the project (see README):
#   make study   regenerate the derivation and the comparative study into reports/
#   make test    run the test suite
# Both create .venv/ and install the pinned dependencies on first use; the commands run
# from the repository root (no install of the project itself is needed; `pip install .`
# works too and provides the nhbot / nhbot-derive entry points).
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: study test derivation bench verify clean-cache

$(STAMP): pyproject.toml requirements.lock
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or run: make PYTHON=python3 ...)"; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements.lock
	@touch $(STAMP)

derivation: $(STAMP)
	$(PY) -m derivation --out reports/derivation

study: derivation
	$(PY) -m toolbox linearize --out reports/control --gains-study
	$(PY) -m toolbox verify --out reports/lyapunov
	$(PY) -m toolbox study --out reports/paper-study

bench: $(STAMP)
	$(PY) -m toolbox bench --out reports/bench

test: $(STAMP)
	$(PY) -m pytest -n 2 -q

clean-cache:
	rm -rf .cache

# The two entry points of the project (see README):
#   make study   regenerate the derivation, the linearisation, the Lyapunov verification with its
#                certificates, the comparative study and the no-slip section (MuJoCo) into reports/
#   make test    run the test suite (everything)
# Both create .venv/ and install the pinned dependencies (requirements.lock) on first use; the
# commands run from the repository root (no install of the project itself is needed; `pip install .`
# works too and provides the nhbot / nhbot-derive entry points).  The venv gets a .pth file naming
# this checkout, so `import toolbox, derivation` works from any directory with .venv/bin/python.
# Also: make test-fast (the fast tier: pytest -m "not slow", well under a minute with a warm
# cache), make verify (Lyapunov verification into reports/lyapunov), make campaign (the robustness
# campaigns into reports/campaign and reports/campaign-baselines), make tune (the gain tunings into
# reports/tuning), make lint (ruff + mypy, as
# .ci/run does), make bench, make derivation, make clean-cache.
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
# make verify / make study also write the interval certificates of L_dot <= 0 and the ultimate bounds
# (verify --certify --ultimate, python-flint; CERTIFY_BUDGET boxes each; ~3-5 min); CERTIFY= skips them
CERTIFY ?= 1
CERTIFY_BUDGET ?= 2000
VERIFY_ARGS := $(if $(CERTIFY),--certify --ultimate --budget $(CERTIFY_BUDGET))

.PHONY: study test test-fast lint derivation bench verify clean-cache campaign tune check-reproducible

$(STAMP): pyproject.toml requirements.lock
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "need $(PYTHON) on PATH (or run: make PYTHON=python3 ...)"; exit 2; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements.lock
	$(PY) -c "import pathlib, sysconfig; pathlib.Path(sysconfig.get_paths()['purelib'], 'nhbot-checkout.pth').write_text(str(pathlib.Path.cwd().resolve()) + '\n')"
	@touch $(STAMP)

derivation: $(STAMP)
	$(PY) -m derivation --out reports/derivation

study: derivation
	$(PY) -m toolbox linearize --out reports/control --gains-study
	$(PY) -m toolbox verify --out reports/lyapunov $(VERIFY_ARGS)
	$(PY) -m toolbox study --out reports/paper-study $(if $(wildcard reports/bench/compute-cost.json),--cost reports/bench/compute-cost.json)
	$(PY) -m toolbox study --plant mujoco --mu 1,0.3,0.1 --out reports/no-slip

bench: $(STAMP)
	$(PY) -m toolbox bench --out reports/bench

verify: $(STAMP)
	$(PY) -m toolbox verify --out reports/lyapunov $(VERIFY_ARGS)

# the committed robustness campaigns: campaigns/paper.toml (80,000 runs) into reports/campaign and
# campaigns/baselines.toml (nn vs fierro-lewis, nmpc, nmpc-rti, computed-torque; 640 runs) into
# reports/campaign-baselines; CAMPAIGN_ARGS=--resume continues a killed run from DIR/chunks/ (not tracked)
CAMPAIGN_ARGS ?=
campaign: $(STAMP)
	$(PY) -m toolbox campaign campaigns/paper.toml --out reports/campaign --threads 2 $(CAMPAIGN_ARGS)
	$(PY) -m toolbox campaign campaigns/baselines.toml --out reports/campaign-baselines --threads 2 $(CAMPAIGN_ARGS)

# the committed gain tunings (issue 22): campaigns/tune-nn.toml (nn on the paper's robot over the paper
# campaign's distribution) into reports/tuning/nn-paper and campaigns/tune-tool-point.toml (nn on the
# user robot examples/robots/tool_point.py) into reports/tuning/nn-tool-point; TUNE_ARGS=--resume
# continues a killed run from DIR/tune-state.json (not tracked)
TUNE_ARGS ?=
tune: $(STAMP)
	$(PY) -m toolbox tune campaigns/tune-nn.toml --out reports/tuning/nn-paper --threads 2 $(TUNE_ARGS)
	$(PY) -m toolbox tune campaigns/tune-tool-point.toml --model examples/robots/tool_point.py:robot --out reports/tuning/nn-tool-point --threads 2 $(TUNE_ARGS)

# `make study` with NumPy's other SIMD dispatch path (the best x86-64 feature group this CPU has,
# X86_V4 on AVX-512 machines, X86_V3 on AVX2 ones, disabled through NPY_DISABLE_CPU_FEATURES), then
# fail if any committed report changed: the committed outputs must not depend on the CPU (README,
# "The same answer on every machine").  .ci/run runs it after the tests.
check-reproducible: $(STAMP)
	@git diff --quiet -- reports || { echo "check-reproducible: reports/ has uncommitted changes before the run"; exit 2; }
	NPY_DISABLE_CPU_FEATURES="$$($(PY) -c 'from numpy._core._multiarray_umath import __cpu_features__ as f; print(next((g for g in ("X86_V4", "X86_V3") if f.get(g)), ""))')" \
		$(MAKE) --no-print-directory study
	@git status --porcelain -- reports | grep . && { echo "check-reproducible: make study with the other dispatch path changed the committed reports above"; exit 1; } || echo "check-reproducible: reports/ unchanged"

test: $(STAMP)
	$(PY) -m pytest -n 2 -q

test-fast: $(STAMP)
	$(PY) -m pytest -n 2 -q -m "not slow" --hypothesis-profile=fast

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m mypy

clean-cache:
	rm -rf .cache

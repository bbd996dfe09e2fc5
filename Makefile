# Quick start: `make demo` (sets up and runs the main job), `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.apap_mi-installed
TORCH_SPEC ?= torch==2.13.0
export HF_HUB_OFFLINE ?= 1

LOCK := requirements.lock
LATEST := .venv-latest
PIP_QUIET := --quiet --disable-pip-version-check

.PHONY: setup test test-all test-latest lock demo bench clean-venv

setup: $(STAMP)

# The tested set of versions: torch first (the CPU wheel; otherwise pip would pull a multi-GB CUDA build),
# then every other package exactly as requirements.lock pins it, then apap_mi itself without resolving.
# Re-runs when the lock changes; idempotent otherwise.
$(STAMP): $(LOCK) pyproject.toml .ci/setup-system.sh
	bash .ci/setup-system.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install $(PIP_QUIET) "$(TORCH_SPEC)"
	$(PY) -m pip install $(PIP_QUIET) -r $(LOCK)
	$(PY) -m pip install $(PIP_QUIET) --no-deps --no-build-isolation -e .
	$(PY) -m pip check
	$(PY) -c "import apap_mi, drjit, mitsuba; mitsuba.set_variant('llvm_ad_rgb'); print('apap_mi ready, libLLVM:', __import__('os').environ.get('DRJIT_LIBLLVM_PATH'))"
	touch $(STAMP)

# A fresh venv resolved from pyproject.toml's ranges alone, as a user's `pip install` would today.
$(LATEST)/.resolved: pyproject.toml
	rm -rf $(LATEST)
	$(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install $(PIP_QUIET) "$(TORCH_SPEC)"
	$(LATEST)/bin/python -m pip install $(PIP_QUIET) -e ".[dev]"
	touch $@

# Does the newest set that the ranges admit still pass? Prints what differs from the lock first.
test-latest:
	rm -f $(LATEST)/.resolved
	$(MAKE) $(LATEST)/.resolved
	$(PYTHON) .ci/lock.py diff $(LOCK) $(LATEST)/bin/python
	$(LATEST)/bin/python -m pytest -q

# Rewrite requirements.lock from a fresh unlocked resolve; then run `make test` and commit the lock.
lock:
	rm -f $(LATEST)/.resolved
	$(MAKE) $(LATEST)/.resolved
	$(PYTHON) .ci/lock.py write $(LOCK) $(LATEST)/bin/python

test: setup
	$(PY) -m pytest -q

test-all: setup
	$(PY) -m pytest -q -m "slow or not slow"

demo: setup
	$(VENV)/bin/apap-mi demo --out out/demo

bench: setup
	$(PY) experiments/bench_poisson.py

clean-venv:
	rm -rf $(VENV) $(LATEST)

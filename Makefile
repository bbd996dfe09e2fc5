# Quick start: `make demo` (sets up and runs the main job), `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.apap_mi-installed
TORCH_SPEC ?= torch==2.13.0
export HF_HUB_OFFLINE ?= 1

.PHONY: setup test test-all demo bench clean-venv

setup: $(STAMP)

# Re-run when the project's dependencies change; idempotent otherwise.
$(STAMP): pyproject.toml .ci/setup-system.sh
	bash .ci/setup-system.sh
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first: the CPU wheel on this disk; otherwise pip would pull a multi-GB CUDA build.
	$(PY) -m pip install --quiet "$(TORCH_SPEC)"
	$(PY) -m pip install --quiet -e ".[dev]"
	$(PY) -c "import apap_mi, drjit, mitsuba; mitsuba.set_variant('llvm_ad_rgb'); print('apap_mi ready, libLLVM:', __import__('os').environ.get('DRJIT_LIBLLVM_PATH'))"
	touch $(STAMP)

test: setup
	$(PY) -m pytest -q

test-all: setup
	$(PY) -m pytest -q -m "slow or not slow"

demo: setup
	$(VENV)/bin/apap-mi demo --out out/demo

bench: setup
	$(PY) experiments/bench_poisson.py

clean-venv:
	rm -rf $(VENV)

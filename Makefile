# The README's two commands live here: `make demo` and `make test`.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
export CONDT_HOME ?= $(CURDIR)/.condt
export HF_HUB_OFFLINE := 1
export MLFLOW_DISABLE_TELEMETRY := true
export RAY_USAGE_STATS_ENABLED := 0

.PHONY: setup demo test bench lint clean

# torch==2.13.0 first: it is the CPU build on this machine's disk; any other spec pulls CUDA (GBs).
$(VENV)/.installed: pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q -U pip setuptools wheel
	$(PY) -c "import torch" 2>/dev/null || $(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[dev,atari,adroit]"
	# the fused CPU kernels (condt/models/cpu_kernels.cpp), built once here rather than in the
	# first train step; without a compiler this says so and training uses the PyTorch path
	$(PY) -c "from condt.models import kernels; kernels.main()"
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(VENV)/bin/condt demo

test: setup
	$(PY) -m pytest -q

bench: setup
	$(PY) -c "import transformers" 2>/dev/null || $(PIP) install -q -e ".[bench]"
	$(VENV)/bin/condt bench all

clean:
	rm -rf $(VENV) .pytest_cache

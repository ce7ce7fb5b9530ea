# The README's commands live here: `make demo`, `make test` (the fast tier) and `make test-all`.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
UV := $(VENV)/bin/uv
# Everything `make` installs comes from this lock (exact versions and hashes), made by `make lock`
# from pyproject.toml. torch is the one package outside it (see TORCH).
LOCK := requirements.lock
LOCK_EXTRAS := dev atari adroit bench postgres policies gpu
LOCK_PYTHON := 3.11
UV_VERSION := 0.13.15
# torch==2.13.0 is the CPU build on this machine kind's disk (pip's find-links); any other spec
# pulls a multi-GB CUDA build. On a GPU machine, install your torch into .venv before `make`.
TORCH ?= torch==2.13.0
export CONDT_HOME ?= $(CURDIR)/.condt
export HF_HUB_OFFLINE := 1
export MLFLOW_DISABLE_TELEMETRY := true
export RAY_USAGE_STATS_ENABLED := 0
export UV_NO_PROGRESS := 1

.PHONY: setup demo test test-all test-latest bench lock lint clean

# uv installs the lock (no resolution, every hash checked); pip, which reads this machine's pip
# configuration, installs torch and uv itself.
$(VENV)/.installed: pyproject.toml $(LOCK)
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -c 'import sys; v = "%d.%d" % sys.version_info[:2]; v == "$(LOCK_PYTHON)" or print( \
	  f"make: warning: $(LOCK) was made for Python $(LOCK_PYTHON), this is {v}; if the install " \
	  "fails, run `make lock` with this Python", file=sys.stderr)'
	$(PY) -m pip install -q "uv==$(UV_VERSION)"
	$(UV) pip install -q --python $(PY) --no-deps --require-hashes -r $(LOCK)
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install -q "$(TORCH)"
	$(UV) pip install -q --python $(PY) --no-deps --no-build-isolation -e .
	$(UV) pip check --python $(PY)
	# the fused CPU kernels (condt/models/fast/cpu_kernels.cpp), built once here rather than in the
	# first train step; without a compiler this says so and training uses the PyTorch path
	$(PY) -c "from condt.models.fast import kernels; kernels.main()"
	touch $@

# The installed packages' bytecode, after every install (what is compiled already is skipped).
# uv writes none, and where PYTHONDONTWRITEBYTECODE is set (as on this machine kind) Python keeps
# none either: every new process (each trial, each of Ray's workers and agents) would compile
# mlflow, pandas, sympy and the rest from source, every time (`import mlflow`: about 4 s without,
# 1.4 s with; benchmarks/import_cost.py). The exit status is not checked: torch ships a file for
# Python 3.12 only (torch/testing/_internal/py312_intrinsics.py), which compileall reports.
compile_bytecode = $(1) -m compileall -q -j 0 "$$($(1) -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')" \
	  > /dev/null || true
$(VENV)/.bytecode: $(VENV)/.installed
	$(call compile_bytecode,$(PY))
	touch $@

setup: $(VENV)/.installed $(VENV)/.bytecode

demo: setup
	$(VENV)/bin/condt demo

# The fast tier: every test not marked slow (no controller process, no Ray cluster of its own, no
# PostgreSQL, no browser; see the markers in pyproject.toml). `test-all` runs every test.
test: setup
	$(PY) -m pytest -q -m "not slow" --durations=15

test-all: setup
	$(PY) -m pytest -q --durations=40

# ruff's rules and settings are in pyproject.toml ([tool.ruff]); `ruff check --fix` applies the safe
# fixes. No `ruff format --check`: the code is not in ruff's format (it would rewrite most files).
lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(PY) benchmarks/figures.py all

# Regenerate the lock from pyproject.toml, resolved for CPython $(LOCK_PYTHON) on Linux with torch
# fixed to $(TORCH) (its CPU build, so no CUDA wheels). The pins already in the lock are kept where
# pyproject still allows them, so adding a dependency moves nothing else; `make lock UPGRADE=1`
# takes the newest versions the ranges allow today (after `make test-latest` passed).
# uv reads pip's find-links (where the CPU torch wheel lies) only when told, so it is passed on.
lock: setup
	links=$$($(PY) -m pip config get global.find-links 2>/dev/null); \
	echo "$(TORCH)" > $(VENV)/torch-constraint.txt; \
	$(UV) pip compile pyproject.toml $(addprefix --extra ,$(LOCK_EXTRAS)) \
	  --python-version $(LOCK_PYTHON) --python-platform x86_64-manylinux_2_28 \
	  $${links:+--find-links $$links} -c $(VENV)/torch-constraint.txt --no-emit-package torch \
	  --generate-hashes $(if $(UPGRADE),--upgrade) --custom-compile-command "make lock" -o $(LOCK)

# The canary: the newest versions pyproject allows (torch kept at $(TORCH)), in a scratch venv,
# through the whole suite. Run it before `make lock`, and whenever an upstream release may have
# broken something; it prints what differs from the lock first.
LATEST := .venv-latest
test-latest: setup
	rm -rf $(LATEST)
	$(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install -q "$(TORCH)"
	$(UV) pip install -q --python $(LATEST)/bin/python -e ".[$(subst $(space),$(comma),$(LOCK_EXTRAS))]"
	$(call compile_bytecode,$(LATEST)/bin/python)
	$(UV) pip check --python $(LATEST)/bin/python
	@echo "test-latest: newest versions that differ from $(LOCK) (< lock, > newest):"
	@diff <(sed -n 's/^\([A-Za-z0-9._-]*==[^ ]*\).*/\1/p' $(LOCK) | tr 'A-Z_' 'a-z-' | sort) \
	      <($(UV) pip freeze -q --python $(LATEST)/bin/python --exclude-editable | grep -v -E '^(torch|pip)==' | \
	        tr 'A-Z_' 'a-z-' | sort) && echo "  none" || true
	$(LATEST)/bin/python -c "from condt.models.fast import kernels; kernels.main()"
	$(LATEST)/bin/python -m pytest -q

clean:
	rm -rf $(VENV) $(LATEST) .pytest_cache

comma := ,
space := $() $()

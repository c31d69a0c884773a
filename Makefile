# `make demo` and `make test` each build .venv on a fresh clone, then run.
VENV := .venv
# Python 3.12 where it is installed (pyenv's shim needs PYENV_VERSION to find it): lerobot 0.7.1, which the LeRobot
# tests need, requires it. Else python3: everything but lerobot works from 3.10, and its tests skip.
PYTHON ?= $(shell PYENV_VERSION=3.12 python3.12 -c 'import sys; print(sys.executable)' 2>/dev/null || echo python3)
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-slow lint bench mutants clean

# PyPI has no CPU-only torch: torch pulls ~3 GB of CUDA wheels. pip unpacks from downloaded copies (peak 11.4 GB on
# disk, 140 s); uv hard-links the unpacked wheels from a cache on the same disk and leaves out triton (peak 6.6 GB,
# 30 s), which is what lets a small CI disk hold the install. The cache lives in .venv so that it is on
# the same file system (a copy, not a link, otherwise) and goes with `make clean`. --system-certs: uv's built-in CA
# roots reject a TLS-inspecting proxy (as here) that pip, through the system bundle, accepts.
# Anything that builds from an sdist (pybullet-arm64 where it has no wheel: it ships them for CPython 3.10-3.13 on
# Linux x86-64, macOS and Windows) builds with Python's own compile flags and -g0 appended, which drops the debug
# information they ask for: pybullet's build takes a third less and its library is 18 MB instead of 108, with the
# same machine code. The flags are given whole because setuptools' compiler replaces its defaults (-O3 included) by
# CFLAGS rather than adding to them.
BUILD_CFLAGS := $(shell $(PYTHON) -c 'import sysconfig; print(sysconfig.get_config_var("CFLAGS") or "")') -g0
$(STAMP): pyproject.toml install-overrides.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q uv==0.13.8
	CFLAGS="$(BUILD_CFLAGS)" CXXFLAGS="$(BUILD_CFLAGS)" UV_CACHE_DIR=$(VENV)/uv-cache UV_LINK_MODE=hardlink $(VENV)/bin/uv pip install -q --system-certs --python $(PY) --override install-overrides.txt -e ".[dev,libero]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m safefilter demo

# Two pytest workers (pytest-xdist) on CI's 2 cores; the slow tests run in their own step, `make test-slow`, which
# .ci/run calls after `make test`: the two cross-checks (2 000 chunks against PyBullet, ~90 s each) and the three
# tests that start Ray or torchrun or build and install the wheel (~25-30 s each).
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) tools/import_contract.py
	$(PY) -m pytest -q -n 2 -m "not slow"

test-slow: $(STAMP)
	$(PY) -m pytest -q -n 2 -m slow

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) tools/import_contract.py

bench: $(STAMP)
	$(PY) -m safefilter bench kinematic

# Curated safety mutants (tools/mutants.py), each applied to a temporary copy: every one must be killed.
mutants: $(STAMP)
	$(PY) tools/mutants.py

clean:
	rm -rf $(VENV) build *.egg-info

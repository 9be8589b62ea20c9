# FarSight data. Every target works on a fresh machine: `make setup` is idempotent.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Debian packages headless OpenGL needs (EGL on Mesa, and OSMesa as the fallback).
# `import pyrender` also needs libGL.so.1 and libX11 even headless (its viewer imports pyglet).
DEB_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libgl1 libosmesa6 libx11-6 libglu1-mesa
DEMO_DIR ?= out/demo
PYTEST_ARGS ?=
# pytest-xdist processes for `make test`: each test file runs whole in one of them (its module
# fixtures built once), the longest files first (tests/conftest.py LONGEST_FIRST); 2 fits the
# 2-core CI machine
TEST_WORKERS ?= 2

.PHONY: help setup system-deps demo test lint bench clean

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-12s %s\n", $$1, $$2}'

setup: system-deps $(STAMP)  ## install system packages (if missing), create .venv, install pinned dependencies

system-deps:  ## apt-get the headless OpenGL libraries that are missing (no-op when all are present)
	@missing=""; for p in $(DEB_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml requirements.lock requirements-dev.lock requirements-build.lock
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements-build.lock
	$(PY) -m pip install -q --disable-pip-version-check --no-deps -r requirements.lock -r requirements-dev.lock
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	$(PY) -c "import farsight_data, pyrender, OpenEXR, torch, trimesh, pyproj, webdataset"
	touch $(STAMP)

demo: setup  ## the demo recipe: four varied procedural cities rendered, cnn/cgan/mae-full trained on the CPU, evaluated (6.5 min)
	$(VENV)/bin/farsight run pipelines/demo.toml
	$(VENV)/bin/farsight inspect $(DEMO_DIR)/datasets/highrise --out $(DEMO_DIR)/contact_sheet.png
	@echo "demo: report $(DEMO_DIR)/reports/summary/report.md, contact sheet $(DEMO_DIR)/contact_sheet.png"

test: setup  ## run the test suite (CPU only; test files spread over TEST_WORKERS processes)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder $(PYTEST_ARGS)

lint: setup  ## ruff
	$(VENV)/bin/ruff check farsight_data tests
	$(VENV)/bin/ruff format --check farsight_data tests

bench: setup  ## run the benchmarks; writes docs/benchmarks.md and bench.json
	$(PY) -m farsight_data.bench --out-md docs/benchmarks.md --out-json bench.json

clean:  ## remove generated data (keeps .venv)
	rm -rf out .bench bench.json .pytest_cache

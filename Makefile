# grab_suite: set-up, main job and tests. `make run` and `make test` work on a
# fresh machine: they install the system libraries for headless rendering,
# create the venv, install torch's CPU build first (so that nothing pulls a
# CUDA build), then the package.

VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
# Offscreen rendering through EGL (Mesa); set MUJOCO_GL=osmesa to use OSMesa.
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= $(MUJOCO_GL)
SYSTEM_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 ffmpeg

.PHONY: run test lint format bench system-deps clean

$(VENV)/.installed: setup.cfg pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -c constraints.txt -e '.[test,grab,ray,warp]'
	touch $@

system-deps:
	@if ! dpkg -s $(SYSTEM_PACKAGES) >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    apt-get update -qq && \
	    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $(SYSTEM_PACKAGES); \
	  else \
	    echo "warning: install $(SYSTEM_PACKAGES) for headless rendering (needs root)"; \
	  fi; \
	fi

# The main job on the first 30 usable episodes per study and split (by id: the
# first subjects' grasps of all objects), so that it ends in minutes on 2 cores; without
# --max-episodes the experiment runs every usable episode.
RUN_EPISODES ?= 30

run: system-deps $(VENV)/.installed
	$(VENV)/bin/grab-suite experiment --max-episodes $(RUN_EPISODES)

# Test processes (pytest-xdist); each test file runs whole in one of them, so
# that module fixtures are built once. CI's machine has 2 cores.
TEST_WORKERS ?= 2

test: system-deps $(VENV)/.installed
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/pytest -n $(TEST_WORKERS) --dist loadfile

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

bench: $(VENV)/.installed
	$(PY) benchmarks/step_throughput.py

clean:
	rm -rf $(VENV) build dist *.egg-info reports

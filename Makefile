# Two commands do everything on a fresh machine:
#   make demo   set up .venv and run the main job (synthetic log -> ... -> report)
#   make test   set up .venv and run the test suite (and the lint and format checks)
# The venv is reused: the install step only reruns when pyproject.toml changes.

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo-out

.PHONY: test test-fast test-bare demo lint bench clean-venv ros1

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# torch is pinned here (and only here) to the CPU build that this install step uses;
# pyproject keeps an open range so GPU users can bring their own build.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest -q

# The suite without the tests marked slow (end-to-end training and the longer CLI runs):
# under a minute, for the edit-test loop. `make test` still runs everything.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

# The suite in a second venv holding the package without any extra (no transformers,
# rosbags, onnx, mcap): what needs an extra must skip with the reason, never fail.
BARE := .venv-bare
$(BARE)/.installed: pyproject.toml
	$(PYTHON) -m venv $(BARE)
	$(BARE)/bin/python -m pip install --quiet --upgrade pip
	$(BARE)/bin/python -m pip install --quiet torch==2.13.0
	$(BARE)/bin/python -m pip install --quiet -e . pytest
	touch $@
test-bare: $(BARE)/.installed
	$(BARE)/bin/python -m pytest -q

demo: $(STAMP)
	$(BIN)/vstrong demo --out $(DEMO_OUT)

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	for f in benchmarks/[a-z]*.py; do echo "== $$f"; OMP_WAIT_POLICY=PASSIVE $(BIN)/python $$f || exit 1; done

# ROS 1 (Debian's packages) for the live node `vstrong ros1` and tests/ros1: installs the
# apt packages when missing (as root) and lets the venv import Debian's rospy through a .pth
# file. A .pth line is appended to sys.path after the venv's site-packages, so the venv's
# numpy / torch / cv2 / yaml still win over Debian's copies.
ROS1_APT := ros-core python3-rospy python3-rosgraph python3-roslaunch python3-std-msgs \
	python3-nav-msgs python3-sensor-msgs python3-geometry-msgs python3-tf2-msgs
ros1: $(STAMP)
	@if ! command -v roscore >/dev/null || ! /usr/bin/python3 -c 'import rospy, nav_msgs.msg, sensor_msgs.msg, tf2_msgs.msg' 2>/dev/null; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    export DEBIAN_FRONTEND=noninteractive; \
	    apt-get install -y --no-install-recommends $(ROS1_APT) || { apt-get update -qq && apt-get install -y --no-install-recommends $(ROS1_APT); } || exit 1; \
	  else echo "make ros1: ROS 1 is not installed; run: sudo apt-get install -y $(ROS1_APT)" >&2; exit 1; fi; \
	fi
	$(BIN)/python -c 'import site, pathlib; from vstrong.utils.atomic import atomic_write_text; atomic_write_text(pathlib.Path(site.getsitepackages()[0], "vstrong-ros1.pth"), "/usr/lib/python3/dist-packages\n")'
	$(BIN)/python -c 'import sys, numpy, torch, cv2, yaml, rospy; bad = [m.__name__ for m in (numpy, torch, cv2, yaml) if not m.__file__.startswith(sys.prefix)]; assert not bad, f"Debian copies shadow the venv: {bad}"; print("make ros1: rospy", rospy.__file__)'

clean-venv:
	rm -rf $(VENV) $(BARE)

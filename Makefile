# diffdesign_ros developer tasks. `make help` lists them.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.setup-stamp
PYTEST_ARGS ?=
# ROS 2 interface package (msg_defs/ -> diffdesign_msgs), built with colcon from the PyPI wheels.
ROS_STAMP := $(VENV)/.ros-stamp
ROS_BUILD ?= build
ROS_INSTALL ?= install
ROS_LOG ?= log
INTERFACES_STAMP := $(ROS_INSTALL)/.diffdesign_msgs.stamp
MSG_SRCS := $(wildcard msg_defs/msg/*.msg msg_defs/srv/*.srv msg_defs/action/*.action) \
	msg_defs/CMakeLists.txt msg_defs/package.xml
VENV_ABS = $(abspath $(VENV))

.PHONY: help setup test lint run demo-sim bench bench-dds figures clean ros interfaces

help:  ## list targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-10s %s\n", $$1, $$2}'

setup: $(STAMP)  ## create the venv (VENV=.venv) and install pinned deps + the package (editable)

# Re-runs only when the venv is missing or a requirements/packaging file changed.
$(STAMP): requirements.txt requirements-dev.txt setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q pip==26.3
	$(PIP) install -q -r requirements.txt -r requirements-dev.txt
	$(PIP) install -q --no-deps --no-build-isolation -e .
	touch $@

# The suite runs on TEST_WORKERS processes (pytest-xdist; 0 runs it in this process), whole test
# files per worker so that a file's ROS graph stays on one worker. The interface package is
# built first, once, not by whichever worker's test needs it first.
TEST_WORKERS ?= 2
test: setup interfaces  ## run the test suite (TEST_WORKERS=2; extra pytest args: PYTEST_ARGS=...)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile test $(PYTEST_ARGS)

lint: setup  ## ruff over the repo
	$(VENV)/bin/ruff check .

run: interfaces  ## the main job: nodes up, diffusion_refine beside CMA-ES on Contain (128 calls), nodes down
	mkdir -p out
	$(VENV)/bin/diffdesign optimize --up --task contain --goal 0.45 0.2 --budget 128 \
		--method diffusion_refine --vs cmaes --png out/contain_refine.png

demo-sim: setup  ## simulate Contain with the flat tool -> out/contain_flat.{gif,png} (no ROS)
	mkdir -p out
	$(VENV)/bin/diffdesign simulate --task contain --design flat \
		--gif out/contain_flat.gif --png out/contain_flat.png

bench: setup  ## simulator benchmark, JSON output
	$(VENV)/bin/diffdesign bench sim --json

figures: setup  ## rebuild every study's tables and figures from its committed records (runs nothing)
	bash bench/cost_vs_calls.sh report
	$(VENV)/bin/diffdesign study data-quality --report --quiet
	$(VENV)/bin/diffdesign study ps-vs-gauss --report --quiet
	$(VENV)/bin/diffdesign study guidance --report --quiet
	$(VENV)/bin/diffdesign study guidance --backend learned --report --quiet
	$(VENV)/bin/diffdesign baselines --tasks 8 --budget 64 --methods adam --backends adam=learned \
		--out docs/figures/cost_vs_calls_learned --report --quiet
	$(VENV)/bin/diffdesign study conditioning --report --out docs/figures/conditioning --quiet
	$(VENV)/bin/diffdesign study retrain-loop --report --out docs/retrain_loop --quiet

bench-dds: interfaces  ## evaluate over DDS vs in process, 16 Contain designs, JSON output
	$(VENV)/bin/diffdesign bench dds --json

ros: $(ROS_STAMP)  ## install the pinned ROS 2 wheels + rosbags into the venv (requirements-ros.txt)

# All three files in one resolve, so the ROS closure honours the project's pins.
$(ROS_STAMP): $(STAMP) requirements-ros.txt
	$(PIP) install -q -r requirements.txt -r requirements-dev.txt -r requirements-ros.txt
	touch $@

interfaces: $(INTERFACES_STAMP)  ## build msg_defs/ (diffdesign_msgs) with colcon into ROS_INSTALL=install

# The venv is the ROS underlay: the wheels install an ament prefix (share/, lib/, include/) at the
# venv root. AMENT_PREFIX_PATH is needed at configure time (typesupport discovery); PATH puts the
# venv's python first. Re-runs when a .msg/.srv/.action, CMakeLists.txt or package.xml changes.
$(INTERFACES_STAMP): $(ROS_STAMP) $(MSG_SRCS)
	PATH="$(VENV_ABS)/bin:$$PATH" AMENT_PREFIX_PATH="$(VENV_ABS)" CMAKE_PREFIX_PATH="$(VENV_ABS)" \
	$(VENV)/bin/colcon --log-base $(ROS_LOG) build --base-paths msg_defs \
		--build-base $(ROS_BUILD) --install-base $(ROS_INSTALL) \
		--cmake-args -DBUILD_TESTING=OFF -DPython3_EXECUTABLE="$(VENV_ABS)/bin/python"
	touch $@

clean:  ## remove build outputs (keeps the venv)
	rm -rf build install log out bags *.egg-info

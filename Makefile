# diffdesign_ros developer tasks. `make help` lists them.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.setup-stamp
PYTEST_ARGS ?=

.PHONY: help setup test lint run bench clean

help:  ## list targets
	@grep -E '^[a-z]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-7s %s\n", $$1, $$2}'

setup: $(STAMP)  ## create the venv (VENV=.venv) and install pinned deps + the package (editable)

# Re-runs only when the venv is missing or a requirements/packaging file changed.
$(STAMP): requirements.txt requirements-dev.txt setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q pip==26.3
	$(PIP) install -q -r requirements.txt -r requirements-dev.txt
	$(PIP) install -q --no-deps --no-build-isolation -e .
	touch $@

test: setup  ## run the test suite (extra pytest args: PYTEST_ARGS=...)
	$(PY) -m pytest -q test $(PYTEST_ARGS)

lint: setup  ## ruff over the repo
	$(VENV)/bin/ruff check .

run: setup  ## the main job: simulate the contain task with a flat tool
	mkdir -p out
	$(VENV)/bin/diffdesign simulate --task contain --design flat \
		--gif out/contain_flat.gif --png out/contain_flat.png

bench: setup  ## simulator benchmark, JSON output
	$(VENV)/bin/diffdesign bench sim --json

clean:  ## remove build outputs (keeps the venv)
	rm -rf build install log out *.egg-info

# The two commands: `make demo` runs the main job, `make test` runs the whole suite.
# Both create .venv and install the package with its pinned dependencies
# (requirements/*.txt, read by setup.py) when needed.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
# Every run gets its own DDS domain and localhost-only discovery (tests/conftest.py
# does the same for pytest runs started by hand).
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell $(PYTHON) -c 'import os, random; print(random.SystemRandom().randrange(1, 200))')

.PHONY: demo test lint venv clean

venv: $(STAMP)

$(STAMP): setup.py setup.cfg package.xml requirements/base.txt requirements/ros.txt requirements/dev.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet setuptools==80.9.0
	$(BIN)/python -m pip install --quiet -e '.[ros,test]'
	touch $@

demo: $(STAMP)
	$(BIN)/beatup_demo $(DEMO_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check src tests bench setup.py
	$(BIN)/python -c "from catkin_pkg.package import parse_package; p = parse_package('package.xml'); p.validate(); print('package.xml ok:', p.name, p.version, 'format', p.package_format)"

test: lint
	$(BIN)/python -m pytest $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) build install log .pytest_cache .ruff_cache

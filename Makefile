# The README's two commands: `make test` and `make demo`. Both build .venv from nothing.
# `make lint` runs ruff and mypy alone (test/test_lint.py runs the same within `make test`).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Keep in step with LINT_PATHS in test/test_lint.py; mypy takes its files from pyproject.toml.
LINT_PATHS := hi2gsloc_ros test benchmarks launch setup.py

# Keep DDS discovery on this machine and away from other ROS graphs.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export ROS_DOMAIN_ID ?= 42
export MAVLINK20 := 1
export OMP_NUM_THREADS ?= 2
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: venv test lint demo bench clean

venv: $(STAMP)

# tools/build_tf2_msgs.sh generates tf2_msgs (no Jazzy wheel) with the rosidl wheels just installed (/tf output).
$(STAMP): requirements-dev.txt constraints-dev.txt setup.py tools/build_tf2_msgs.sh \
          tools/tf2_msgs/package.xml tools/tf2_msgs/CMakeLists.txt tools/tf2_msgs/msg/TFMessage.msg
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements-dev.txt -c constraints-dev.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	tools/build_tf2_msgs.sh $(VENV)
	touch $(STAMP)

test: $(STAMP)
	ROS_PYTHON_CHECK_FIELDS=1 $(PY) -m pytest -q -p no:cacheprovider test

lint: $(STAMP)
	$(PY) -m ruff check $(LINT_PATHS)
	$(PY) -m mypy

demo: $(STAMP)
	$(PY) -m hi2gsloc_ros.cli.demo --out demo_out

clean:
	rm -rf $(VENV) build install log demo_out .mypy_cache .ruff_cache

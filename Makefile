# Two commands set everything up on a fresh machine:
#   make demo   -- the daemon against the built-in simulated harbour scenario
#   make test   -- the test suite (what CI runs)
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint typecheck bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/edge demo $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(ARGS)

lint: $(STAMP)
	$(BIN)/ruff check edge drivers plugins simulators tests bench

typecheck: $(STAMP)
	$(BIN)/mypy

bench: $(STAMP)
	@# one resolve over the test and bench sets, so neither breaks the other's pins
	$(BIN)/pip install --quiet -e '.[dev,bench]'
	@# Open3D's wheel links libusb; Debian names the package libusb-1.0-0
	-@ldconfig -p | grep -q libusb-1.0 || apt-get install -y -q libusb-1.0-0 >/dev/null
	$(BIN)/python bench/bench_xt32_decode.py
	$(BIN)/python bench/bench_ouster_decode.py
	$(BIN)/python bench/bench_features.py
	$(BIN)/python bench/bench_lidar_pipeline.py
	$(BIN)/edge bench clustering
	$(BIN)/edge bench rfe
	$(BIN)/edge bench truncation
	$(BIN)/edge bench plan-view

clean:
	rm -rf $(VENV) build *.egg-info

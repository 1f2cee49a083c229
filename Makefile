# Every target sets itself up: a virtual environment in .venv with manyhands installed.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
export MUJOCO_GL ?= egl

.PHONY: demo test test-slow bench lint clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,learn,real,rerun,lerobot,objects]'
	touch $@

demo: $(BIN)/.installed  ## the main job on the embedded default (no camera, no download)
	$(BIN)/manyhands demo --out out/demo

test: $(BIN)/.installed  ## the default (fast) test suite
	@bash scripts/install_libusb.sh || echo "libusb-1.0 missing (apt-get install libusb-1.0-0): the Open3D tests will skip"
	$(BIN)/pytest -q

test-slow: $(BIN)/.installed  ## the multi-minute tests too
	$(BIN)/pip install --quiet -e '.[test,learn,cluster]'
	$(BIN)/pytest -q -m "slow or not slow"

lint: $(BIN)/.installed
	$(BIN)/ruff check manyhands tests benchmarks

clean:
	rm -rf $(VENV) out .pytest_cache

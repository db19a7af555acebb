# The two README commands: `make demo` and `make test`. Both create .venv when needed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test bench venv clean train

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

venv: $(STAMP)

# The PPA1 mission on the embedded simulator with the live dashboard; the edge method flies it
# until weights/manifest.toml lists the trained U-Net (then the mission's own detector).
demo: $(STAMP)
	$(VENV)/bin/inspector sim missions/ppa1.toml

# Three workers on CI's 2 cores: the real-time flights wait on the simulators most of the time
# (one flight uses 0.4-0.65 of a core; with two workers the whole suite averaged 1.0 core). The
# PX4 SITL tests share one worker (instance numbers), the embedded mission flights two groups
# (xdist groups set in tests/conftest.py), so at most three flights run at once; everything else
# fills in around them. The 25 slowest tests are listed at the end (CI logs show where the time goes).
TEST_WORKERS ?= 3
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --durations=25

bench: $(STAMP)
	$(PY) -m bench.run --out bench/results.json

# Optional: training needs the `train` extra (CPU torch 2.13.0).
train-env: $(STAMP)
	$(PY) -m pip install --quiet torch==2.13.0 onnx onnxscript

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info

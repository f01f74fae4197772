# Fresh machine: `make test` or `make demo` installs everything into .venv first.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test test-quick lint demo bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

# two or more worker processes (pytest-xdist), one test file per worker so a file's
# module fixtures (Dask clusters, pipeline runs) are built once: 6.5 instead of ~10.5 min
# on 2 cores.  One file or test alone: `.venv/bin/python -m pytest tests/test_x.py`
XDIST := -n auto --maxprocesses 4 --dist loadfile

# tests/warm_numba.py first compiles the pipeline's kernels in one process (its docstring:
# concurrent first compiles in the workers gave kernel variants that differ in the last bits)
test: lint
	$(BIN)/python tests/warm_numba.py
	$(BIN)/python -m pytest $(XDIST)

test-quick: lint
	$(BIN)/python tests/warm_numba.py
	$(BIN)/python -m pytest $(XDIST) -m "not slow"

demo: $(STAMP)
	$(BIN)/lumitexel demo -o lumitexel-demo

bench: $(STAMP)
	$(BIN)/python benchmarks/studio_end_to_end.py
	$(BIN)/python benchmarks/synthetic_five.py
	$(BIN)/python benchmarks/svbrdf_synthetic.py
	$(BIN)/python benchmarks/lm_throughput.py
	$(BIN)/python benchmarks/projection_throughput.py
	$(BIN)/python benchmarks/kernel_sums.py
	$(BIN)/python benchmarks/normals_synthetic.py
	$(BIN)/python benchmarks/normals_throughput.py
	$(BIN)/python benchmarks/normals_studio.py
	$(BIN)/python benchmarks/relighting.py
	$(BIN)/python benchmarks/resample_throughput.py
	$(BIN)/python benchmarks/model_relighting.py
	$(BIN)/python benchmarks/calibration.py
	$(BIN)/python benchmarks/studio_throughput.py
	$(BIN)/python benchmarks/psm_real.py

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info

# Quickstart targets. Each one creates .venv on first use, so it works on a fresh machine.
#   make demo   set up, then train + evaluate the demo pipeline on the built-in synthetic data
#   make test   set up, then run ruff and the whole test suite
#   make bench-gpu  on a machine with one CUDA GPU: the gpu tests, then the ops / VFM / step timings
#   (benchmarks/bench_step_ab.py compares two source trees: run it by hand, see its docstring)
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.vg3s-installed
# the CPU build of torch 2.13.0 lies on disk here; any other spec would pull a multi-GB CUDA build
TORCH_SPEC ?= torch==2.13.0
DEMO_ARGS ?= +vfm=vggt +adapter=hgfa

.PHONY: setup demo test lint bench bench-gpu clean

$(STAMP): pyproject.toml plugins/vg3s-example/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e ".[dev]" -e plugins/vg3s-example
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(PY) -m vg3s $(DEMO_ARGS)

lint: setup
	$(PY) -m ruff check src tests plugins benchmarks

test: lint
	$(PY) -m pytest -q -n auto --dist loadfile tests plugins/vg3s-example/tests

bench: setup
	for b in $(filter-out benchmarks/bench_gpu.py benchmarks/bench_step_ab.py,$(wildcard benchmarks/bench_*.py)); do $(PY) $$b || exit 1; done

# on a GPU machine: the PyPI torch wheel for Linux is the CUDA build (and `.[dev]` brings triton); writes bench_gpu.json
bench-gpu: setup
	$(PY) benchmarks/bench_gpu.py

clean:
	rm -rf $(VENV) outputs multirun .pytest_cache .ruff_cache

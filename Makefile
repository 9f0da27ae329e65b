# Two entry points on a fresh machine: `make demo` and `make test`. Each bootstraps .venv
# from pyproject.toml + constraints.txt (pins, incl. torch/torchvision) before running:
# `make test` (and the benchmarks) install the `dev` extra, `make demo` only the `demo` extra
# (what the demo runs; no Ray, OpenCV, PyAV, datasets...). Each install has its own stamp.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEMO_STAMP := $(VENV)/.installed-demo

.PHONY: venv venv-demo test test-slow demo bench bench-method bench-method-axes clean

CFFCONVERT := $(VENV)/cffconvert-env/bin/cffconvert

# cffconvert pins jsonschema 3, which the library cannot use: it gets a venv of its own.
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'
	test -x $(CFFCONVERT) || { $(PYTHON) -m venv $(VENV)/cffconvert-env && $(VENV)/cffconvert-env/bin/pip install -q cffconvert==2.0.0; }
	touch $(STAMP)

# the demo's dependencies only; a .venv that already has the dev extra has them all
$(DEMO_STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[demo]'
	touch $(DEMO_STAMP)

venv: $(STAMP)

venv-demo: $(DEMO_STAMP)

test: $(STAMP)
	CFFCONVERT=$(CFFCONVERT) $(BIN)/python -m pytest -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

demo: $(DEMO_STAMP)
	$(BIN)/python -m builders.demo --out demo-out

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_loader.py --out benchmarks/results
	$(BIN)/python benchmarks/bench_download.py --out benchmarks/results
	$(BIN)/python benchmarks/bench_sfm.py --out benchmarks/results
	$(BIN)/python benchmarks/bench_baseline.py --out benchmarks/results
	$(BIN)/python benchmarks/bench_cli_startup.py --out benchmarks/results
	$(BIN)/python benchmarks/bench_clipfind.py --out benchmarks/results

# The method end to end (build → stage 1 → calibration → stage 2 at max_cali_err none/30/15/7 →
# held-out evaluation); SIZE=tiny|small|full|paper. Report: experiment-method-$(SIZE)/report.md
SIZE ?= small
bench-method: $(STAMP)
	$(BIN)/acciturn experiment method --size $(SIZE) --out experiment-method-$(SIZE)

# the calibration filter where stage 1 generalises (the fixture's axis drawings; ~15 min)
bench-method-axes: $(STAMP)
	$(BIN)/python benchmarks/bench_method_axes.py --out bench-method-axes

clean:
	rm -rf $(VENV) demo-out benchmarks/results

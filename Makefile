# SPARQ developer and user commands. Everything installs into ./.venv.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
JOBS   ?= 2

.PHONY: setup demo monitor-demo test test-slow bench clean

setup: $(STAMP)

# torch is installed first and pinned here (the CPU wheel); pyproject only asks for torch>=2.3.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

QUICKSTART := data/quickstart

# The main job on the embedded default: a gallery of the synthetic world, the quickstart
# dataset (generated once: a rerun only checks that it is complete and of the current config),
# then training and testing SPARQ on it.
demo: setup
	MPLBACKEND=Agg $(PY) -m sparq.viz.gallery --out docs/images/synthetic_gallery.png
	$(PY) generate.py +dataset=quickstart out_dir=$(QUICKSTART)
	MPLBACKEND=Agg $(PY) train.py +experiment=quickstart

# The runtime monitor on one synthetic scene (docs/images/monitor_demo.png): trains the runtime
# model on the quickstart data (exporting its bundle when fitting ends) unless BUNDLE is given.
BUNDLE ?= outputs/runtime/bundle
monitor-demo: setup
	$(PY) generate.py +dataset=quickstart out_dir=$(QUICKSTART)
	test -f $(BUNDLE)/monitor.json || MPLBACKEND=Agg $(PY) train.py +experiment=runtime callbacks.export_bundle.out_dir=$(abspath $(BUNDLE))
	$(PY) -m sparq.monitor.demo $(BUNDLE) --backend onnx --out docs/images/monitor_demo.png

test: setup
	$(PY) -m pytest -q -n $(JOBS)

test-slow: setup
	$(PY) -m pytest -q -n $(JOBS) -m slow

bench: setup
	OMP_NUM_THREADS=1 $(PY) benchmarks/bench_synthetic.py
	OMP_NUM_THREADS=1 $(PY) benchmarks/bench_tree.py
	OMP_NUM_THREADS=1 $(PY) benchmarks/bench_labelling.py
	OMP_NUM_THREADS=1 $(PY) benchmarks/bench_scenarionet.py
	$(PY) benchmarks/bench_generate.py
	$(PY) benchmarks/bench_training.py
	$(PY) benchmarks/bench_monitor.py --model runtime --model default

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis outputs multirun

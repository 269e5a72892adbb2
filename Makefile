# SPARQ developer and user commands. Everything installs into ./.venv.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
JOBS   ?= 2

.PHONY: setup demo test test-slow bench clean

setup: $(STAMP)

# torch is installed first and pinned here (the CPU wheel); pyproject only asks for torch>=2.3.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

demo: setup
	MPLBACKEND=Agg $(PY) -m sparq.viz.gallery --out docs/images/synthetic_gallery.png

test: setup
	$(PY) -m pytest -q -n $(JOBS)

test-slow: setup
	$(PY) -m pytest -q -n $(JOBS) -m slow

bench: setup
	$(PY) benchmarks/bench_synthetic.py

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis outputs multirun

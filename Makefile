# Two commands for a new user: `make demo` and `make test`. Each sets up what it needs on first run.
PY ?= python3.11
VENV := .venv
VENV42 := .venv42
PYTHON := $(VENV)/bin/python
PYTHON42 := $(VENV42)/bin/python
PYTEST_ARGS ?=

.PHONY: demo test test50 test42 lint bench build validate wheels samples clean

$(VENV)/.installed: requirements-bpy50.txt
	$(PY) -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -r requirements-bpy50.txt
	touch $@

$(VENV42)/.installed: requirements-bpy42.txt
	$(PY) -m venv $(VENV42)
	$(VENV42)/bin/pip install --quiet --upgrade pip
	$(VENV42)/bin/pip install --quiet -r requirements-bpy42.txt
	touch $@

wheels/.fetched: blender_manifest.toml tools/fetch_wheels.py $(VENV)/.installed
	$(PYTHON) tools/fetch_wheels.py
	touch $@

wheels: wheels/.fetched

demo: $(VENV)/.installed
	$(PYTHON) tools/demo.py

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check anticipation_addon tests tools sample_blends

test50: $(VENV)/.installed wheels/.fetched
	$(PYTHON) -m pytest $(PYTEST_ARGS)

test42: $(VENV42)/.installed wheels/.fetched
	$(PYTHON42) -m pytest $(PYTEST_ARGS)

# The whole suite on both ends of the supported range (Blender 4.2 LTS and 5.0).
test: lint test50 test42

bench: $(VENV)/.installed
	$(PYTHON) tools/bench.py

build: $(VENV)/.installed wheels/.fetched
	$(PYTHON) tools/build_extension.py

validate: $(VENV)/.installed
	$(PYTHON) tools/build_extension.py --validate-only

samples: $(VENV)/.installed $(VENV42)/.installed
	$(PYTHON) sample_blends/make_samples.py

clean:
	rm -rf build out .pytest_cache

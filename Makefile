# Two entry points: `make run` (the main job on the embedded defaults) and `make test`.
# Each creates the project's .venv on first use (and again when pyproject.toml changes).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# the suite on every core, a test file per worker (its module fixtures run once); PYTEST_ARGS= for one process
PYTEST_ARGS ?= -n auto --dist loadfile

.PHONY: run test lint ui bench clean-venv

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $@

run: $(VENV)/.installed
	$(PY) src/main.py $(ARGS)

test: $(VENV)/.installed
	$(PY) -m pytest $(PYTEST_ARGS) $(ARGS)

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check src tests
	$(VENV)/bin/ruff format --check src tests

ui: $(VENV)/.installed
	$(VENV)/bin/mlflow ui --backend-store-uri sqlite:///$(CURDIR)/mlflow.db --port 5000

bench: $(VENV)/.installed
	$(PY) src/bench.py $(ARGS)

clean-venv:
	rm -rf $(VENV)

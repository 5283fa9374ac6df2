# Two entry points: `make run` (the main job on the embedded defaults) and `make test`.
# Each creates the project's .venv on first use (and again when pyproject.toml changes).
# `make test` leaves out the tests marked long (a Ray head, a Slurm cluster, an MLflow server, the
# paper-sized pinned run: minutes each); `make test-long` runs just those (.ci/run runs both).
# Also: `make test-fast` (the tests not marked slow, for the edit-test loop), `make docs` (the
# documentation site, built --strict into site/), `make ui` (the MLflow UI on the project's store).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# the suite on every core, a test file per worker (its module fixtures run once), the files in
# tests/conftest.py's order (the longest first, so the workers finish together: xdist's own
# reorder is by the number of tests); PYTEST_ARGS= for one process
PYTEST_ARGS ?= -n auto --dist loadfile --no-loadscope-reorder

.PHONY: run test test-long test-stress test-fast lint docs ui bench clean-venv

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $@

run: $(VENV)/.installed
	$(PY) src/main.py $(ARGS)

# every test but those marked long (they take minutes each: `make test-long`)
test: $(VENV)/.installed
	$(PY) -m pytest $(PYTEST_ARGS) -m "not long" $(ARGS)

# the long tests (servers, races, stress), one file after another: they start many processes each
test-long: $(VENV)/.installed
	$(PY) -m pytest -m "long and not stress" $(ARGS)

# the SIGTERM stress test (signals at random moments of >= 30 short runs, then their resume)
test-stress: $(VENV)/.installed
	$(PY) -m pytest -m stress $(ARGS)

# the tests not marked slow (no multirun subprocesses, clusters or servers): about a minute
test-fast: $(VENV)/.installed
	$(PY) -m pytest $(PYTEST_ARGS) -m "not slow" $(ARGS)

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check src tests
	$(VENV)/bin/ruff format --check src tests

docs: $(VENV)/.installed
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --site-dir site

# prints the address that opens on the runs of UI_EXPERIMENT (MLflow 3 opens on its GenAI page)
UI_EXPERIMENT ?= qmax-cartpole
UI_PORT ?= 5000
ui: $(VENV)/.installed
	@$(PY) scripts/ui_url.py --db $(CURDIR)/mlflow.db --experiment $(UI_EXPERIMENT) --port $(UI_PORT)
	$(VENV)/bin/mlflow ui --backend-store-uri sqlite:///$(CURDIR)/mlflow.db --port $(UI_PORT)

bench: $(VENV)/.installed
	$(PY) src/bench.py $(ARGS)

clean-venv:
	rm -rf $(VENV)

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

PEERS_VENV := .venv-peers
PEERS_PY := $(PEERS_VENV)/bin/python

.PHONY: run test test-long test-stress test-fast lint docs ui bench clean-venv peers peers-test

# .venv with what `make run` and `make test` need (the package and its test extra); the long
# tests and the docs add their extras to the same .venv on first use
$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $@

$(VENV)/.installed-dev: $(VENV)/.installed
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $@

$(VENV)/.installed-docs: $(VENV)/.installed
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[docs]'
	touch $@

run: $(VENV)/.installed
	$(PY) src/main.py $(ARGS)

# every test but those marked long (they take minutes each: `make test-long`)
test: $(VENV)/.installed
	$(PY) -m pytest $(PYTEST_ARGS) -m "not long" $(ARGS)

# the long tests (servers, races, stress), one file after another: they start many processes each
test-long: $(VENV)/.installed-dev
	$(PY) -m pytest -m "long and not stress" $(ARGS)

# the SIGTERM stress test (signals at random moments of >= 30 short runs, then their resume)
test-stress: $(VENV)/.installed-dev
	$(PY) -m pytest -m stress $(ARGS)

# the tests not marked slow (no multirun subprocesses, clusters or servers): about 4 minutes on two cores
test-fast: $(VENV)/.installed
	$(PY) -m pytest $(PYTEST_ARGS) -m "not slow" $(ARGS)

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check src tests tests_peers
	$(VENV)/bin/ruff format --check src tests tests_peers

# the peers' environment: torch from the project's pinned spec first (the local CPU build), so
# that d3rlpy's own torch requirement is already met and pip pulls no CUDA build
$(PEERS_VENV)/.installed: requirements-peers.txt
	$(PYTHON) -m venv $(PEERS_VENV)
	$(PEERS_PY) -m pip install --quiet --disable-pip-version-check 'torch==2.13.*'
	$(PEERS_PY) -m pip install --quiet --disable-pip-version-check -r requirements-peers.txt
	touch $@

peers: $(PEERS_VENV)/.installed

# the conversion into d3rlpy's MDPDataset and its training, in .venv-peers (one test exports a
# real dataset with the project's .venv)
peers-test: $(PEERS_VENV)/.installed $(VENV)/.installed
	$(PEERS_PY) -m pytest tests_peers $(ARGS)

docs: $(VENV)/.installed-docs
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
	rm -rf $(VENV) $(PEERS_VENV)

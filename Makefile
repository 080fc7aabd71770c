# moedrive: the two commands a newcomer needs.
#   make demo   - set up, record data in the embedded simulator, train + evaluate the four ablations, write the report
#   make test   - set up, lint, run the whole test suite
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.moedrive-installed

.PHONY: install test lint format demo study bench clean

# Python may cache compiled modules here even where the environment says not to (CI machines set
# PYTHONDONTWRITEBYTECODE=1): the suite and the pipelines start many interpreters, and each would otherwise compile
# moedrive's sources again (about 2.5 CPU-s an interpreter). The caches are __pycache__/ folders (.gitignore).
unexport PYTHONDONTWRITEBYTECODE

$(STAMP): pyproject.toml setup.py plugins/moedrive-example-plugin/pyproject.toml plugins/moedrive-test-plugin/pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade --quiet pip
	$(PY) -m pip install --quiet -e ".[dev,sim,launchers]"
	$(PY) -m pip install --quiet -e plugins/moedrive-example-plugin
	$(PY) -m pip install --quiet -e plugins/moedrive-test-plugin
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# The suite in one worker per core (pytest-xdist, a module per worker at a time), then the scheduler tests
# (tests/slurm: one one-node SLURM cluster, started once) on their own. TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= auto
test: lint
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadscope --ignore=tests/slurm
	$(PY) -m pytest -q tests/slurm

demo: $(STAMP)
	SDL_VIDEODRIVER=offscreen $(VENV)/bin/moedrive demo

study: $(STAMP)
	SDL_VIDEODRIVER=offscreen $(VENV)/bin/moedrive study

bench: $(STAMP)
	$(VENV)/bin/moedrive bench --out outputs/bench/bench.json

clean:
	rm -rf outputs multirun .pytest_cache

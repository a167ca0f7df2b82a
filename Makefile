# twinsync: `make up` runs the system on its defaults, `make test` passes the tests.
# Both create .venv and install on first use (and again when pyproject.toml changes).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: install up test lint bench experiment clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@

install: $(STAMP)

up: install
	$(VENV)/bin/twinsync experiment

experiment: install
	$(VENV)/bin/twinsync experiment $(ARGS)

test: install
	$(VENV)/bin/ruff check common services tests bench
	$(PY) -m pytest -q

lint: install
	$(VENV)/bin/ruff check common services tests bench

bench: install
	$(PY) bench/bench_experiment.py

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache *.egg-info

# twinsync: `make up` runs the system on its defaults, `make test` passes the tests.
# Both create .venv and install on first use (and again when pyproject.toml changes).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: install up replay test lint bench experiment clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[all,dev]'
	touch $@

install: $(STAMP)

# `make up` variables (each optional): CONFIG FLEET ARCH CLOCK SEED DURATION MODEL LOG SCENARIO DELAY LOSS NET LIVE
# (LIVE=1: watch it in the Foxglove app on ws://127.0.0.1:8765; LIVE=PORT or HOST:PORT elsewhere)
UP_FLAGS = $(if $(CONFIG),--config $(CONFIG)) $(if $(FLEET),--fleet $(FLEET)) \
           $(if $(ARCH),--arch $(ARCH)) $(if $(CLOCK),--clock $(CLOCK)) $(if $(SEED),--seed $(SEED)) \
           $(if $(DURATION),--duration $(DURATION)) $(if $(MODEL),--model $(MODEL)) $(if $(LOG),--log $(LOG)) \
           $(if $(SCENARIO),--scenario $(SCENARIO)) $(if $(NET),--net $(NET)) \
           $(if $(DELAY),--delay $(DELAY)) $(if $(LOSS),--loss $(LOSS)) \
           $(if $(LIVE),--live $(if $(filter 1,$(LIVE)),8765,$(LIVE)))

up: install
	$(VENV)/bin/twinsync up $(UP_FLAGS)

# `make replay FILE=run.mcap [ARCH=all] [CLOCK=lockstep] [STREAM=uplink] [SPEED=10] [LOG=out.mcap]`
# (SPEED paces a realtime replay: give CLOCK=realtime with it)
replay: install
	@test -n "$(FILE)" || { echo "make replay: set FILE=path/to/run.mcap" >&2; exit 2; }
	$(VENV)/bin/twinsync replay $(FILE) $(if $(ARCH),--arch $(ARCH)) $(if $(CLOCK),--clock $(CLOCK)) \
	    $(if $(STREAM),--stream $(STREAM)) $(if $(SPEED),--speed $(SPEED)) $(if $(LOG),--log $(LOG))

experiment: install
	$(VENV)/bin/twinsync experiment $(ARGS)

test: install
	$(VENV)/bin/ruff check common services tests bench
	$(PY) -m pytest -q -n auto

lint: install
	$(VENV)/bin/ruff check common services tests bench

# every benchmark, one table, bench/results.json (each script can also be run alone: see bench/README.md)
bench: install
	$(PY) bench/run_all.py

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache *.egg-info

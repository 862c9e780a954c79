# Two commands set up everything on a fresh machine with python3 >= 3.11 and make:
#   make run    create/update .venv, install, start the service on its embedded default
#   make test   same set-up, then the whole test suite (unit, integration, vcan)
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test test-unit test-vcan bench clean venv

venv: $(STAMP)

# Re-install whenever pyproject.toml changes; the stamp records the last install.  The `ray` extra is
# optional for users (mrr-hil sweep --engine ray) but the suite tests that engine, so it is installed here.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,ray]'
	@touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/mrr-hil run

test: test-unit test-vcan

test-unit: $(STAMP)
	$(PY) -m pytest -q

test-vcan: $(STAMP)
	$(PY) -m tools.vcan.run_suite $(VCAN_ARGS)

bench: $(STAMP)
	$(PY) bench/codec.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

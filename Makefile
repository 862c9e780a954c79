# Two commands set up everything on a fresh machine with python3 >= 3.11 and make:
#   make run    create/update .venv, install, start the service on its embedded default
#   make test   same set-up, then the whole test suite (unit, integration, vcan)
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test test-unit test-vcan test-realtime bench clean venv chromium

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

# The unit and vcan suites side by side (the vcan suite is mostly a QEMU guest, niced: the unit suite
# takes the other core; -Otarget keeps each one's output in one block), then the tests that keep the
# wall clock, alone on the machine: a real-time robot must not share its cores with a TCG guest.
test: $(STAMP)
	@$(MAKE) --no-print-directory -j2 -Otarget test-unit test-vcan
	@$(MAKE) --no-print-directory test-realtime

test-unit: $(STAMP)
	@tools/ensure_chromium.sh
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -q -m "not vcan and not realtime" --durations=15

test-realtime: $(STAMP)
	$(PY) -m pytest -q -m realtime --durations=6

test-vcan: $(STAMP)
	$(PY) -m tools.vcan.run_suite $(VCAN_ARGS)

# the system's Chromium for the browser tests (apt where missing; one line where it cannot)
chromium:
	@tools/ensure_chromium.sh

bench: $(STAMP)
	$(PY) bench/codec.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

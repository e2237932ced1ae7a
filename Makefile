# The two commands a newcomer needs: `make run` and `make test` (README.md).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export OPENBLAS_NUM_THREADS := 1
export OMP_NUM_THREADS := 1

.PHONY: install browser lint test test-unit test-api test-slow run bench openapi demo

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP) browser

# Debian's chromium for the browser tests (api_tests/test_pages.py), when missing and apt-get is usable;
# never fails: otherwise the reason goes to .venv/chromium-install.txt and those tests skip quoting it.
browser:
	@scripts/install_chromium.sh $(VENV)/chromium-install.txt

lint: install
	$(VENV)/bin/ruff check .

# Unit tests only (no broker, no server).
test-unit: install
	$(PY) -m pytest -q sysid/tests service/tests worker/tests

# API tests: start their own broker (free port), uvicorn and RQ workers.
test-api: install
	$(PY) -m pytest -q api_tests

# Everything but the slow sweeps: lint, unit tests and API tests (pyproject: addopts = -m "not slow").
test: lint
	$(PY) -m pytest -q

# The full accuracy sweeps marked @pytest.mark.slow (their representative subsets run in `make test`).
test-slow: install
	$(PY) -m pytest -q -m slow

# The whole stack on one machine; honours SYSID_PORT, SYSID_WORKERS, SYSID_DATA_DIR, REDIS_URL. Ctrl-C stops it.
run: install
	$(PY) -m service.run

# A tour: the stack (started if none answers), a DaISy record and an MCAP file, every kind through the CLI.
demo: install
	$(PY) scripts/demo.py

# Regenerate the committed API contract.
openapi: install
	$(PY) scripts/export_openapi.py > openapi.yaml

bench: install
	for b in bench/*.py; do $(PY) $$b || exit 1; done

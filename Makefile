# ecoleaf — the two commands a newcomer needs: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
HOST ?= 127.0.0.1
PORT ?= 8000
PYTEST_ARGS ?=
# Throwaway PostgreSQL for `make test` when ECOLEAF_TEST_POSTGRES_URL is not set and the server binaries exist.
PG_BIN ?= $(lastword $(sort $(wildcard /usr/lib/postgresql/*/bin)))
PG_PORT ?= 54339
PG_DIR ?= /tmp/ecoleaf-make-pg-$(PG_PORT)
PG_RUN := $(if $(filter 0,$(shell id -u)),runuser -u postgres --,)

.PHONY: install migrate demo serve worker test bench pg-start pg-stop

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,postgres,celery]'
	touch $@

install: $(VENV)/.installed

migrate: install
	$(BIN)/ecoleaf migrate

# Migrates ./var/ecoleaf.db, creates the demo fleet, uploads the demo trips through the API, serves.
demo: install
	$(BIN)/ecoleaf migrate
	$(BIN)/ecoleaf demo --host $(HOST) --port $(PORT)

serve: install
	$(BIN)/ecoleaf serve --host $(HOST) --port $(PORT)

worker: install
	$(BIN)/ecoleaf worker

test: install
	@set -e; \
	if [ -z "$$ECOLEAF_TEST_POSTGRES_URL" ] && [ -x "$(PG_BIN)/pg_ctl" ]; then \
	  $(MAKE) --no-print-directory pg-start; \
	  trap '$(MAKE) --no-print-directory pg-stop' EXIT; \
	  export ECOLEAF_TEST_POSTGRES_URL=postgresql+psycopg://postgres@127.0.0.1:$(PG_PORT)/ecoleaf_test; \
	fi; \
	echo "PostgreSQL tests: $${ECOLEAF_TEST_POSTGRES_URL:-skipped (no server)}"; \
	$(BIN)/python -m pytest $(PYTEST_ARGS)

bench: install
	@set -e; for script in bench/*.py; do echo "== $$script"; $(BIN)/python $$script; done

pg-start:
	@set -e; mkdir -p $(PG_DIR); \
	if [ -n "$(PG_RUN)" ]; then chown postgres $(PG_DIR); fi; \
	if [ ! -f $(PG_DIR)/data/PG_VERSION ]; then \
	  $(PG_RUN) $(PG_BIN)/initdb -D $(PG_DIR)/data -U postgres --auth=trust -E UTF8 >/dev/null; fi; \
	$(PG_RUN) $(PG_BIN)/pg_ctl -D $(PG_DIR)/data -l $(PG_DIR)/log -w \
	  -o "-p $(PG_PORT) -k $(PG_DIR) -c listen_addresses=127.0.0.1 -c fsync=off" start >/dev/null; \
	$(PG_RUN) $(PG_BIN)/createdb -h 127.0.0.1 -p $(PG_PORT) -U postgres ecoleaf_test 2>/dev/null || true

pg-stop:
	@$(PG_RUN) $(PG_BIN)/pg_ctl -D $(PG_DIR)/data -m fast -w stop >/dev/null 2>&1 || true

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
# The exact versions `make install` installs (pip constraints) and `make audit` checks; `make lock` rewrites it.
LOCK := requirements.lock
LOCK_VENV ?= /tmp/ecoleaf-lock-venv
EXTRAS := .[test,postgres,celery]

.PHONY: install lock audit migrate demo serve worker test bench pg-start pg-stop

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(VENV)/.installed: pyproject.toml $(LOCK) | $(BIN)/python
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c $(LOCK) -e '$(EXTRAS)'
	touch $@

install: $(VENV)/.installed

# Resolves pyproject's dependencies afresh in a throwaway venv and pins what it installed (not the project).
lock:
	@set -e; rm -rf $(LOCK_VENV); $(PYTHON) -m venv $(LOCK_VENV); \
	$(LOCK_VENV)/bin/python -m pip install -q --upgrade pip; \
	$(LOCK_VENV)/bin/python -m pip install -q -e '$(EXTRAS)'; \
	{ echo "# The exact versions of ecoleaf's dependencies with the extras test, postgres and celery."; \
	  echo "# Written by \`make lock\`; \`make install\` installs them (pip -c), \`make audit\` checks them."; \
	  $(LOCK_VENV)/bin/python -m pip freeze --exclude-editable; } > $(LOCK); \
	rm -rf $(LOCK_VENV); echo "$(LOCK): $$(grep -vc '^#' $(LOCK)) packages pinned"

# pip-audit over the lock with PyPI's vulnerability service. A known vulnerability fails. A package the service
# cannot answer for is listed and counted, loudly, but does not fail: where the registry mirror lacks PyPI's
# per-version JSON (this development machine's does), the audit cannot run, and the run says so (docs/reliability.md).
audit: install
	@set -e; out=$$(mktemp); status=0; \
	$(BIN)/pip-audit --no-deps --disable-pip --progress-spinner off --timeout 20 -r $(LOCK) >$$out 2>&1 || status=$$?; \
	grep -v '^WARNING' $$out || true; \
	pinned=$$(grep -vc '^#' $(LOCK)); skipped=$$(grep -c 'could not be audited' $$out || true); rm -f $$out; \
	if [ $$status != 0 ]; then \
	  echo "pip-audit: FAILED (exit $$status): known vulnerabilities in $(LOCK)? Upgrade them (make lock)."; exit 1; fi; \
	if [ $$skipped = 0 ]; then echo "pip-audit: all $$pinned packages of $(LOCK) audited, no known vulnerability"; \
	elif [ $$skipped = $$pinned ]; then \
	  echo "pip-audit: NOT AUDITED - the vulnerability service answered for none of the $$pinned packages"; \
	else echo "pip-audit: $$((pinned - skipped)) of $$pinned packages audited, no known vulnerability; $$skipped NOT AUDITED (listed above)"; fi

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
	$(BIN)/python -m tests.run_shards $(PYTEST_ARGS)

bench: install
	@set -e; for script in bench/*.py; do echo "== $$script"; $(BIN)/python $$script; done

pg-start:
	@set -e; mkdir -p $(PG_DIR); \
	if [ -n "$(PG_RUN)" ]; then chown postgres $(PG_DIR); fi; \
	if [ ! -f $(PG_DIR)/data/PG_VERSION ]; then \
	  $(PG_RUN) $(PG_BIN)/initdb -D $(PG_DIR)/data -U postgres --auth=trust -E UTF8 >/dev/null; fi; \
	$(PG_RUN) $(PG_BIN)/pg_ctl -D $(PG_DIR)/data -l $(PG_DIR)/log -w \
	  -o "-p $(PG_PORT) -k $(PG_DIR) -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=300" start >/dev/null; \
	$(PG_RUN) $(PG_BIN)/createdb -h 127.0.0.1 -p $(PG_PORT) -U postgres ecoleaf_test 2>/dev/null || true

pg-stop:
	@$(PG_RUN) $(PG_BIN)/pg_ctl -D $(PG_DIR)/data -m fast -w stop >/dev/null 2>&1 || true

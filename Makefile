# Set-up and checks for trackbench. A fresh machine needs only Python 3.11 with pip and venv.

VENV  := .venv
# The stamp lives inside .venv, so deleting .venv also forces a re-install.
STAMP := $(VENV)/.install-stamp

WEB   := web/node_modules/.install-stamp

.PHONY: run test test-fast install system

# Everything the project needs: the venv with the pinned Python deps, the console's JS deps
# from the lock file, and Debian's chromium for the browser tests.
install: $(STAMP) $(WEB) system

# Debian's chromium (the browser tests drive /usr/bin/chromium) and postgresql (the tests start
# a private server from its binaries when none answers on 127.0.0.1:5432); apt-get runs as root.
PG_INITDB = /usr/lib/postgresql/*/bin/initdb
system:
	@missing=""; \
	command -v chromium >/dev/null || missing="$$missing chromium"; \
	command -v $(PG_INITDB) >/dev/null 2>&1 || missing="$$missing postgresql"; \
	if [ -n "$$missing" ]; then \
		apt-get update && apt-get install -y --no-install-recommends $$missing; \
	fi

# npm ci installs exactly the lock file's versions.
$(WEB): web/package-lock.json
	cd web && npm ci --no-audit --no-fund
	touch $@

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || python3 -m venv $(VENV)
	$(VENV)/bin/pip install -e '.[test]'
	touch $@

# The main job: the server with one emulated bench on SQLite (var/trackbench.db) at
# http://127.0.0.1:8000, and its emulated chamber PLC (Modbus TCP on 127.0.0.1:5020, a process
# of its own; TRACKBENCH_CHAMBER= or HOST:PORT overrides it); the first start prints a one-time
# admin password.
run: install
	TRACKBENCH_CHAMBER=$${TRACKBENCH_CHAMBER-emulate} $(VENV)/bin/trackbench serve

# Lint, then the whole test suite. pytest exits 5 when it collects no tests; a suite with no
# tests is broken, so that is turned into a failure with a clear message (make itself would only
# report "Error 5", and callers of make see every failure as exit 2 anyway).
test: install
	$(VENV)/bin/ruff check .
	cd web && npx --no-install eslint .
	$(VENV)/bin/pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; \
	exit $$rc

# Lint, then only the fast, pure tests (marker "unit": no server, subprocess, database, CAN bus
# or browser); needs only the venv. `make test` still runs everything.
test-fast: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -q -m unit; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest selected no unit tests" >&2; exit 1; fi; \
	exit $$rc

# Set-up and checks for trackbench. A fresh machine needs only Python 3.11 with pip and venv.

VENV  := .venv
# The stamp lives inside .venv, so deleting .venv also forces a re-install.
STAMP := $(VENV)/.install-stamp

.PHONY: run test install

# Create the venv if missing and install the project (editable) with its pinned deps.
# Re-runs only when pyproject.toml is newer than the stamp.
install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(VENV)/bin/python || python3 -m venv $(VENV)
	$(VENV)/bin/pip install -e '.[test]'
	touch $@

# The main job. For now: the paper's Figure 6; later this will start the server.
run: $(STAMP)
	$(VENV)/bin/trackbench figures fig6 --out out/fig6

# Lint, then the whole test suite. pytest exits 5 when it collects no tests; a suite with no
# tests is broken, so that is turned into a failure with a clear message (make itself would only
# report "Error 5", and callers of make see every failure as exit 2 anyway).
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; \
	exit $$rc

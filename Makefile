# monopick: the two commands of the README, and helpers.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: run test test-deps lint schemas bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/cell run $(ARGS)

test: lint test-deps
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

# what the tests need beyond pip: iproute2 (`ip netns`, tests/e2e/test_hosts.py), Debian's
# chromium (tests/e2e/test_dashboard.py drives it with playwright: no browser download)
test-deps:
	@command -v ip >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq iproute2; }
	@command -v chromium >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; }

# ruff, mypy and the import contract of pyproject.toml ([tool.importlinter])
lint: $(STAMP)
	$(BIN)/python -m ruff check cell trees drivers sim tests
	$(BIN)/python -m mypy
	$(BIN)/lint-imports

# the JSON Schemas of the bus messages (tests/cell/test_messages.py checks they are current)
schemas: $(STAMP)
	$(BIN)/python -m cell.bus.messages > docs/bus-schemas.json

bench: $(STAMP)
	$(BIN)/cell bench --quick $(ARGS)

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache

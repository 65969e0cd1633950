PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
export NUMBA_CACHE_DIR ?= $(CURDIR)/.venv/numba-cache
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: serve test install browser bench clean lint

$(BIN)/python:
	$(PY) -c 'import sys; assert sys.version_info >= (3, 11), "Python 3.11+ is needed (PY=python3.11 make ...)"'
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e .
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed pyproject.toml
	$(BIN)/pip install -q -e '.[test]'
	touch $@

install: $(VENV)/.installed

# The browser test drives Debian's chromium (never `playwright install`).
browser:
	@command -v chromium >/dev/null 2>&1 || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
	  || echo "warning: could not install chromium; the browser test will be skipped (and fails under CI=true)"

# Starts the service with the demo CT head prepared and the kernels compiled before it listens.
serve: $(VENV)/.installed
	$(BIN)/fvr serve --host $(HOST) --port $(PORT)

# ruff's lint and format check (configured in pyproject.toml)
lint: $(VENV)/.installed-test
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# the lint, then the whole suite
test: lint browser
	$(BIN)/python -m pytest -q

bench: $(VENV)/.installed-test
	$(BIN)/pip install -q -e '.[bench]'
	$(BIN)/python -m bench.core

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info

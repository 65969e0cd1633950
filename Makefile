PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# The compiled kernels are cached in $(VENV)/numba-cache: fvr_numba._jit's rule (NUMBA_CACHE_DIR,
# else the virtual environment's numba-cache, else ~/.cache/fvr_numba/numba), the same for make,
# fvr, plain Python and the service.
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: serve test install browser bench clean lint

# Packages go in with uv when it installs (`pip install uv`: the same versions pip resolves, and the
# test install from an empty cache in 5 s against pip's 54 s, 2026-12-21); UV=0, or a uv that does
# not install or cannot reach the index, falls back to pip.  The venv is made without pip and uv put
# in it by the Python that makes it (`pip --python`; 4.5 s against 10.5 s through the venv's own
# pip); then uv adds pip, which the docs' `.venv/bin/pip install ...` lines use.
UV ?= 1
$(BIN)/python:
	$(PY) -c 'import sys; assert sys.version_info >= (3, 11), "Python 3.11+ is needed (PY=python3.11 make ...)"'
	$(PY) -m venv --without-pip $(VENV)
	@if [ "$(UV)" = 1 ] && $(PY) -m pip --python $(BIN)/python install -q uv 2>/dev/null \
	  && $(BIN)/uv pip install -q --python $(BIN)/python pip 2>/dev/null; then :; \
	else echo "installing with pip (UV=$(UV); no uv)"; $(BIN)/python -m ensurepip --default-pip >/dev/null && $(BIN)/pip install -q --upgrade pip; fi

# pip-install OPTIONS,ARGS: uv when it is in the venv (and UV=1), else (or when uv fails) pip (which
# writes every package's bytecode whatever OPTIONS say)
pip-install = { [ "$(UV)" = 1 ] && [ -x $(BIN)/uv ] && $(BIN)/uv pip install -q $(1) --python $(BIN)/python $(2); } \
	|| $(BIN)/pip install -q $(2)

# the extras the README uses: every reader (formats: nibabel, mrcfile, pydicom, zarr), batches (dask)
# and polyenergetic DRRs (drr: spekpy, xraydb).  `make serve`'s install writes the bytecode of every
# package (uv's --compile-bytecode, as pip does): where PYTHONDONTWRITEBYTECODE is set, as on this
# machine, a Python would otherwise compile numba, scipy... from source at every start.  The test
# install does not (5 s against 20 s of the 7,535 files, a fifth of them the packages' own tests):
# the suite runs with PYTHONDONTWRITEBYTECODE unset, and its first Python to import a module writes
# that module's bytecode (tests/conftest.py imports the test modules in a process of its own beside
# the kernels' warm-up, fvr_numba.testing.warm_suite.start_imports).
EXTRAS ?= formats,dask,drr
TEST_EXTRAS = $(EXTRAS),test
$(VENV)/.installed: $(BIN)/python pyproject.toml
	$(call pip-install,--compile-bytecode,-e '.[$(EXTRAS)]')
	touch $@

$(VENV)/.installed-test: $(BIN)/python pyproject.toml
	$(call pip-install,,-e '.[$(TEST_EXTRAS)]')
	touch $@

install: $(VENV)/.installed

# The browser tests drive Debian's chromium (never `playwright install`): FVR_CHROMIUM, else
# /usr/bin/chromium.  Installing it needs root (or password-less sudo); without it the browser
# tests are skipped with a message, except under CI (CI=true), where they must run: an error.
CHROMIUM_BIN = $(or $(FVR_CHROMIUM),/usr/bin/chromium)
browser:
	@if [ -x "$(CHROMIUM_BIN)" ] || command -v "$(CHROMIUM_BIN)" >/dev/null 2>&1; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ]; then as_root=; \
	elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then as_root="sudo -n"; \
	else as_root=none; fi; \
	if [ "$$as_root" = none ]; then \
	  echo "make browser: $(CHROMIUM_BIN) is missing, and installing Debian's chromium needs root:" >&2; \
	  echo "  run 'sudo apt-get install chromium' (or 'make browser' as root), or set FVR_CHROMIUM to a Chromium binary" >&2; \
	elif $$as_root apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$as_root apt-get install -y -qq chromium >/dev/null; then \
	  exit 0; \
	else echo "make browser: 'apt-get install chromium' failed (see above)" >&2; fi; \
	case "$$(printf %s "$$CI" | tr A-Z a-z)" in ""|0|false|no) \
	  echo "make browser: the browser tests will be skipped" >&2; exit 0;; esac; \
	echo "make browser: CI=$$CI: the browser tests must run; stopping" >&2; exit 1

# Starts the service: it listens at once (/api/health says "state": "warming") while the kernels
# compile in two processes and the demo CT head prepares behind it.
serve: $(VENV)/.installed
	$(BIN)/fvr serve --host $(HOST) --port $(PORT)

# ruff's lint and format check (configured in pyproject.toml)
lint: $(VENV)/.installed-test
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# the lint, then the whole suite, the 20 slowest tests listed at the end, on TEST_JOBS pytest-xdist
# workers (one test file per worker at a time, so that a module's live server starts once; the
# kernels are compiled before the workers start, tests/conftest.py; TEST_JOBS=0: one process).
# Two by default: on this 2-core machine, kernel cache filled, load ~1 (2026-12-21), the suite took
# 216 s of pytest on two workers against 322 s in one process (both workers busy to the end);
# earlier, at load 1.3-10, two measured no faster.
TEST_JOBS ?= 2
# The suite runs with PYTHONDONTWRITEBYTECODE unset, as a user's Python does (this machine sets it):
# with it, every process the suite starts compiled the project's sources again and re-did pytest's
# assertion rewriting of its plugins' packages (schemathesis, hypothesis, zarr: 361 modules; a
# pytest process's start 5.05 CPU-s against 2.6 with them cached).  The bytecode goes in .venv and
# the __pycache__ folders of the tree.
test: lint browser
	env -u PYTHONDONTWRITEBYTECODE $(BIN)/python -m pytest -q -n $(TEST_JOBS) --dist loadfile --durations=20

bench: $(VENV)/.installed-test
	$(call pip-install,,-e '.[bench]')
	$(BIN)/python -m bench.core

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info

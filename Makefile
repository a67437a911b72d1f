# Quick start: `make demo` runs the main job, `make test` runs the tests.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-dev

.PHONY: demo test test-slow test-all lint docs clean test-deps

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/fdi demo --exit-after-diagnosis

# Debian packages the tests need: Chromium (the dashboard test drives it headless through
# Playwright) and openssl (the Zenoh TLS test makes its certificates with it)
test-deps:
	@command -v chromium >/dev/null && command -v openssl >/dev/null || { \
	  S=$$( [ "$$(id -u)" -eq 0 ] || echo sudo ); \
	  $$S apt-get update -q && DEBIAN_FRONTEND=noninteractive \
	  $$S apt-get install -y -q --no-install-recommends chromium openssl; }

# `make test` leaves out the tests marked slow: the long real-process drills (tens of
# seconds each, paced by the simulator: the two-host failover, the scenario runner, the
# replays of recorded traffic, kill -9 and restart); `make test-slow` runs those alone,
# `make test-all` every test. CI runs test and test-slow.
# TEST_WORKERS=4 runs the tests in 4 processes (pytest-xdist, a test module per worker); the
# default, 0, runs them in this one: on 2 cores 4 workers starved services past the tests'
# 5 s HTTP timeouts (2 of 450 failed in a clean-clone CI run)
TEST_WORKERS ?= 0
PYTEST := $(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadscope
test: $(STAMP) test-deps
	$(PYTEST) -m "not slow"

test-slow: $(STAMP) test-deps
	$(PYTEST) -m slow

test-all: $(STAMP) test-deps
	$(PYTEST)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy
	$(BIN)/lint-imports

docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

clean:
	rm -rf $(VENV) data site .pytest_cache .mypy_cache .ruff_cache

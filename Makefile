# One command per developer task. `make run` and `make test` are the two a
# newcomer needs; both create the virtual environment on first use.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CONFIG ?= config/default.toml

.PHONY: setup promtool run test test-all bench load soak fuzz lint typecheck check check-long browser clean audit deploy-test

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

# Chromium for the dashboard's browser test (Debian's package; Playwright drives it).
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  echo "installing Debian's chromium for the browser test"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
	  || echo "chromium could not be installed: the browser test will be skipped"; }
	@command -v pdftoppm >/dev/null 2>&1 || { \
	  echo "installing Debian's poppler-utils for the report's print test"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq poppler-utils >/dev/null) \
	  || echo "poppler-utils could not be installed: the report's print test will be skipped"; }

# promtool (Prometheus's rule checker, from Debian's prometheus package) for the alert-rule test,
# unpacked into the virtual environment; nothing is installed system-wide.
promtool: $(VENV)/bin/promtool
$(VENV)/bin/promtool: | $(STAMP)
	@if command -v promtool >/dev/null 2>&1; then ln -sf "$$(command -v promtool)" $@; else \
	  echo "fetching Debian's prometheus package for promtool (the alert-rule check)"; \
	  tmp=$$(mktemp -d); \
	  ( cd $$tmp && { apt-get download -qq prometheus >/dev/null 2>&1 || \
	    { apt-get update -qq >/dev/null 2>&1 && apt-get download -qq prometheus >/dev/null 2>&1; }; } \
	    && dpkg -x prometheus_*.deb root ) && cp $$tmp/root/usr/bin/promtool $@ \
	  || echo "promtool could not be installed: the alert-rule check by promtool will be skipped"; \
	  rm -rf $$tmp; fi

# The main job on the embedded default: simulator -> live worker -> SQLite + Parquet under var/, API on 127.0.0.1:8000.
run: setup
	$(BIN)/deci run --config $(CONFIG)

# ruff and mypy first (about 25 s), then the suite. The project's modules are compiled first: the
# suite starts many `deci` processes, and an environment with PYTHONDONTWRITEBYTECODE would
# otherwise compile them again in each one.
test: setup browser promtool lint typecheck
	@$(BIN)/python -m compileall -q service ingest tests >/dev/null
	$(BIN)/python -m pytest

# Long runs (a simulated year, large corpora) as well, and the container deployment (deploy-test).
test-all: setup browser promtool deploy-test
	$(BIN)/python -m pytest --run-slow --ignore=tests/deploy

# docker/compose.yaml built and run for real with podman (no Docker daemon or image registry
# needed): installs what is missing (Debian's podman, runc, debootstrap; podman-compose from PyPI),
# builds the images from Debian packages (docker/local/build-images.sh, as root) and runs
# tests/deploy. Without podman the test says so and skips.
deploy-test: setup
	@command -v podman >/dev/null 2>&1 && command -v runc >/dev/null 2>&1 && command -v debootstrap >/dev/null 2>&1 || { \
	  echo "installing Debian's podman, runc and debootstrap for the deployment test"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman runc debootstrap >/dev/null) \
	  || echo "podman could not be installed: the deployment test will be skipped"; }
	@test -x $(BIN)/podman-compose || $(BIN)/pip install --quiet podman-compose \
	  || echo "podman-compose could not be installed: the deployment test will be skipped"
	@if command -v podman >/dev/null 2>&1; then \
	  CONTAINERS_CONF=$${CONTAINERS_CONF:-$(CURDIR)/tests/deploy/containers.conf} sh docker/local/build-images.sh $(CURDIR)/var/deploy; fi
	$(BIN)/python -m pytest tests/deploy --run-slow -p no:cacheprovider

bench: setup
	$(BIN)/python -m tests.benchmarks

# Five minutes of load on loopback (deci serve + deci ingest at 2,000 lines/s, 50 clients, 20 SSE),
# once with deci serve --workers 1 and once with --workers 2 (LOAD_WORKERS): latency per endpoint
# side by side; fails when a criterion of tests/load/driver.py is not met.
LOAD_WORKERS ?= 1,2
load: setup
	$(BIN)/python -m tests.benchmarks.bench_load --duration 300 --workers $(LOAD_WORKERS) --strict

# The long fuzz run of the ingest: FUZZ_COUNT malformed inputs (NMEA streams and files, CSV, Parquet;
# a fifth of them, about a million lines, through both NMEA decoders, which must agree);
# the first failing input is written to var/fuzz/crashes (replay: python -m tests.fuzz --replay FILE).
FUZZ_COUNT ?= 1000000
FUZZ_JOBS  ?= 2
fuzz: setup
	$(BIN)/python -m tests.fuzz --count $(FUZZ_COUNT) --jobs $(FUZZ_JOBS)

# The soak: the load of `make load` for SOAK_MINUTES (default 30), sampled every SOAK_SAMPLE_S
# (default 30 s; 10 s under 10 minutes): RSS, fds and threads of the server and the worker, the SQLite
# WAL's size and p50/p99 per endpoint into var/soak/soak.csv and soak.png. Fails when memory grows
# (> 1 % per 10 minutes over the second half), fds or threads drift, or a p99 of the last 5 minutes is
# over 1.5x the first 5's (criteria in tests/load/soak.py).
SOAK_MINUTES ?= 30
soak: setup
	SOAK_MINUTES=$(SOAK_MINUTES) $(BIN)/python -m tests.load.soak

lint: setup
	$(BIN)/ruff check service ingest tests

# Known vulnerabilities in the installed dependencies (pip-audit asks the PyPI advisory service;
# AUDIT_FLAGS="-s osv" asks OSV instead). Fails when a package has one, or could not be checked.
AUDIT_FLAGS ?=
audit: setup
	$(BIN)/pip-audit --progress-spinner off --skip-editable --strict --desc on $(AUDIT_FLAGS)

typecheck: setup
	$(BIN)/mypy

# Lint, type checks and the suite (bounded fuzzing, fault, load and security tests included).
check: test

# The long versions as well: slow tests (fault runs, load for minutes) and a million fuzzed inputs.
check-long: lint typecheck test-all fuzz

clean:
	rm -rf $(VENV) var .pytest_cache

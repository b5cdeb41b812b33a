# scourwatch: every target installs what it needs into .venv from pinned versions.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
PYTEST_ARGS ?=
## pytest-xdist: one worker per core; tests/conftest.py groups and orders the work
XDIST ?= -n auto --dist loadgroup --no-loadscope-reorder

.PHONY: all install demo test test-fast bench lint experiments false-alarms clean browser

all: test

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade "pip==26.3"
	$(PY) -m pip install --quiet -c constraints.txt -e '.[dev]'
	@touch $(STAMP)

install: $(STAMP)

## The main job: the blind-test demo on the embedded SQLite default.
demo: $(STAMP)
	$(VENV)/bin/scourwatch demo

## The dashboard browser tests drive the system Chromium (Debian package, never a download).
CHROMIUM := /usr/bin/chromium
browser:
	@if [ -x $(CHROMIUM) ]; then :; \
	elif [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then \
	  echo "make: installing chromium and chromium-driver with apt-get (dashboard browser tests)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver; \
	else \
	  echo "make: $(CHROMIUM) is missing and this is not root: install it with" \
	    "'sudo apt-get install chromium chromium-driver'; the dashboard browser tests" \
	    "are skipped (and fail under CI=true) without it" >&2; \
	fi

## The whole pytest suite, SQLite and PostgreSQL.
test: $(STAMP) browser
	@$(PY) -m pytest $(XDIST) $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests, which counts as a failure" >&2; exit 1; fi; \
	exit $$rc

## Skip the long seeded simulations (for quick local iterations only; CI runs `make test`).
test-fast: $(STAMP)
	$(PY) -m pytest $(XDIST) -m "not slow" $(PYTEST_ARGS)

## Benchmarks: writes BENCHMARKS.md with the machine, the command and median figures.
bench: $(STAMP)
	$(PY) -m benchmarks.run --output BENCHMARKS.md

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(VENV)/bin/lint-imports

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache

## Regenerate docs/results.md and its figures from seeded simulations.
experiments: $(STAMP)
	$(PY) -m experiments.run --output docs/results.md

## The false-alarm rate on a 10,000-train healthy run (docs/false-alarms.md; ~30 min cold).
false-alarms: $(STAMP)
	$(PY) -m experiments.false_alarms --output docs/false-alarms.md

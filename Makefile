# Set-up and the quick-start commands. Everything installs into .venv from nothing.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.install-stamp

.PHONY: install run test test-fast lint typecheck format bench clean browser

$(STAMP): pyproject.toml constraints.txt plugins/cstr-cascade/pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[all,test,dev]" -e plugins/cstr-cascade
	touch $(STAMP)

install: $(STAMP)

## The main job: Benchmark 1 closed loop on the default combination (mechanistic, casadi-ipopt, direct).
run: $(STAMP)
	$(BIN)/surrogate-nmpc run b1 --out runs/b1 --overwrite

## The whole test suite, after the style checks (ruff lint and format, settings in pyproject.toml) and mypy.
test: lint typecheck browser
	$(BIN)/python -m pytest

## A headless Chromium for the report page's browser test (tests/test_report_page.py skips without one),
## from the system's packages where none is installed and apt-get may be run; never fails the build.
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	  { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && export DEBIAN_FRONTEND=noninteractive && \
	    { timeout 600 apt-get install -y -qq chromium >/dev/null 2>&1 || \
	      { timeout 300 apt-get update -qq >/dev/null 2>&1 && \
	        timeout 600 apt-get install -y -qq chromium >/dev/null 2>&1; }; }; } || \
	  echo "no Chromium installed here (tests/test_report_page.py will skip): apt-get install chromium"

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

## mypy on src/ (settings in pyproject.toml): no error beyond those of tools/mypy-baseline.txt, which only shrinks.
typecheck: $(STAMP)
	$(BIN)/python tools/mypy_baseline.py

## Rewrite the code in the project's style (what `make lint` checks).
format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

## Without the slow closed-loop runs.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow"

## Benchmarks 1 and 2 in full (tables and figures in bench-results/b1, bench-results/b2; interrupted runs resume).
bench: $(STAMP)
	$(BIN)/surrogate-nmpc bench b1 --out bench-results/b1 --resume
	$(BIN)/surrogate-nmpc bench b2 --out bench-results/b2 --resume

clean:
	rm -rf $(VENV) runs bench-results .pytest_cache .mypy_cache

# Two entry points for a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
LINT_STAMP := $(VENV)/.lint-installed
# the ultralytics the FastSAM tests run against (the fastsam extra asks for >=8.4.190,<9)
ULTRALYTICS := ultralytics==8.4.190

.PHONY: demo test test-all lint format bench install clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip >/dev/null
	$(PY) -m pip install -e ".[test]"
	# FastSAM tests: ultralytics without its dependency list, which would add the GUI opencv-python
	# beside opencv-python-headless; the segmenter needs nothing else from it
	$(PY) -m pip install --no-deps "$(ULTRALYTICS)"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/sam6d demo --out out/demo

test: $(STAMP)
	$(PY) -m pytest -q

$(LINT_STAMP): $(STAMP) pyproject.toml
	$(PY) -m pip install -e ".[lint]"
	touch $(LINT_STAMP)

# ruff (lint + format check) and mypy on the package; `make format` rewrites in place
lint: $(LINT_STAMP)
	$(VENV)/bin/ruff check sam6d tests benchmarks
	$(VENV)/bin/ruff format --check sam6d tests benchmarks
	$(VENV)/bin/mypy

format: $(LINT_STAMP)
	$(VENV)/bin/ruff check --fix sam6d tests benchmarks
	$(VENV)/bin/ruff format sam6d tests benchmarks

test-all: $(STAMP)
	$(PY) -m pytest -q -m ""

bench: $(STAMP)
	$(PY) benchmarks/onboarding_and_pipeline.py

clean:
	rm -rf out cache .pytest_cache

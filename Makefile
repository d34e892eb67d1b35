# The README's quick start:  make up   (the whole stack, live twin in the browser)
#                            make test (the whole test suite; .ci/run calls it)
SHELL := /bin/bash
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Debian packages: open3d needs libusb-1.0-0, libgomp1 and libgl1; the browser tests need chromium.
DEBS_RUN := libusb-1.0-0 libgomp1 libgl1
DEBS_TEST := chromium

.PHONY: up test setup debs debs-test bench clean-state

up: setup
	$(VENV)/bin/aerotwin up $(ARGS)

test: setup debs-test
	$(PY) -m pytest $(PYTEST_ARGS)

setup: debs $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (Python 3.11)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

debs:
	@./.ci/debs.sh $(DEBS_RUN)

debs-test:
	@./.ci/debs.sh $(DEBS_TEST)

bench: setup
	for b in bench/*.py; do echo "== $$b"; $(PY) $$b | tail -1; done

clean-state:
	rm -rf var artifacts

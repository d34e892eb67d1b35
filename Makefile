# The README's quick start:  make up   (the whole stack, live twin in the browser)
#                            make test (the whole test suite; .ci/run calls it)
SHELL := /bin/bash
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# Debian packages: open3d needs libusb-1.0-0, libgomp1 and libgl1; the browser tests need chromium; the glTF /
# 3D Tiles tests run the ecosystem's own readers (tests/js/package-lock.json, from the npm registry) under node.
DEBS_RUN := libusb-1.0-0 libgomp1 libgl1
DEBS_TEST := chromium nodejs
JS := tests/js

.PHONY: up test test-fast compose-check debs-run debs-test bench clean-state

up: debs-run $(STAMP)
	$(VENV)/bin/aerotwin up $(ARGS)

test: debs-test $(STAMP) $(JS)/node_modules/.installed
	$(PY) -m pytest $(PYTEST_ARGS)

test-fast: debs-run $(STAMP)  # the inner loop: the pure-code tests of a second or less (markers: tests/conftest.py)
	$(PY) -m pytest -m "not process and not browser and not slow" -n auto $(PYTEST_ARGS)

$(JS)/node_modules/.installed: $(JS)/package-lock.json  # pinned; --ignore-scripts: no package fetches anything
	@command -v npm >/dev/null || ./.ci/debs.sh npm  # Debian splits npm out; nodesource's nodejs bundles it
	npm ci --prefix $(JS) --no-audit --no-fund --ignore-scripts --loglevel=error
	touch $@

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (Python 3.11)"; exit 1; }
	@$(PYTHON) -c "import ensurepip" 2>/dev/null || ./.ci/debs.sh python3.11-venv  # Debian's Python splits venv out
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[all,test]'
	touch $(STAMP)

debs-run:
	@./.ci/debs.sh $(DEBS_RUN)

debs-test:  # one apt-get update at most, for everything the tests need
	@./.ci/debs.sh $(DEBS_RUN) $(DEBS_TEST)

bench: debs-run $(STAMP)
	for b in bench/*.py; do echo "== $$b"; $(PY) $$b | tail -1; done

clean-state:
	rm -rf var artifacts

# The whole stack in containers from compose.yaml, as root on a Debian machine without Docker: installs podman and
# the docker compose v2 CLI, builds the base image from Debian's archive and every service's image, runs
# `docker compose up` and checks it from outside (docs/deploy.md); the last line is one JSON object.
compose-check: debs-test $(STAMP)
	nice -n 5 $(PY) .ci/compose/check.py $(ARGS)

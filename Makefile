# minihumanoid — the two commands a new user needs:
#   make demo   set up .venv; the daemon walks fig8 against the simulated robot over CAN
#               (hil, record and run as three processes), recorded and plotted
#   make test   set up .venv and run the whole test suite (what CI runs)
# and for developers: make lint, make bench (IK against pink, placo, mink), make mutate
# (mutation testing of the core modules: docs/testing.md)
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# the independent MCAP check of the test suite uses Foxglove's reader from the npm registry
# (protobufjs decodes the 3D scene's messages from the schemas in the file)
NPM_PACKAGES := @mcap/core@2 fzstd@0 ajv@8 protobufjs@7
NPM_STAMP := $(VENV)/.npm-installed
export MINIHUMANOID_CACHE_DIR ?= $(CURDIR)/$(VENV)/cache

.PHONY: test demo lint bench mutate clean

$(PY):
	$(PYTHON) -m venv $(VENV)

# (re)install when the project metadata changes
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[test,bench]'
	touch $@

$(NPM_STAMP): Makefile | $(PY)
	@if command -v npm >/dev/null 2>&1 && npm install --silent --no-audit --no-fund --prefix $(VENV)/npm $(NPM_PACKAGES); \
	then touch $@; else echo "npm unavailable or failed: the independent MCAP reader test will be skipped"; fi

test: $(STAMP) $(NPM_STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

demo: $(STAMP)
	$(VENV)/bin/minihumanoid demo --out out/demo

bench: $(STAMP)
	$(VENV)/bin/minihumanoid bench ik

MUTATE_STAMP := $(VENV)/.mutate-installed
$(MUTATE_STAMP): $(STAMP)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[test,bench,mutate]'
	touch $@

# mutation testing (mutmut) of the core modules against their fast tests: tools/mutate.py
mutate: $(MUTATE_STAMP)
	$(PY) tools/mutate.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

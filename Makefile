# minihumanoid — the two commands a new user needs:
#   make demo   set up .venv, walk the paper's fig6 in the kinematic simulation, record and plot it
#   make test   set up .venv and run the whole test suite (what CI runs)
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test demo lint bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)

# (re)install when the project metadata changes
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[test,bench]'
	touch $@

test: $(STAMP)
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

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

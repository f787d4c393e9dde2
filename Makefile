# The README's two commands: `make demo` and `make test`. Both create/refresh .venv and are idempotent.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.cfw-installed

.PHONY: demo test lint format venv clean

venv: $(STAMP)

# (Re)install when pyproject.toml changes; editable so the checkout is what runs; every extra but `pbd` (open3d):
# `all` plus `scale` (Ray, Optuna: the scale-out tests run in CI too).
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[all,scale,dev]'
	@touch $@

demo: $(STAMP)
	$(VENV)/bin/cfw demo --device cpu

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

test: lint
	$(PY) -m pytest -q

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache .mypy_cache *.egg-info

# towerwatch — `make demo` and `make test` work on a fresh clone: they create .venv themselves.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo demo-oracle test test-slow bench models venv clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(PY) -m firmware_host.demo

demo-oracle: $(STAMP)
	$(PY) -m firmware_host.demo --oracle

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

bench: $(STAMP)
	$(VENV)/bin/towerwatch bench

models: $(STAMP)
	$(PY) -m pip install --quiet -c constraints.txt -e '.[train]'
	$(PY) -m models.train.all

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache

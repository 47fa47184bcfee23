# The two set-up commands of the README: `make demo` and `make test`. Both build .venv first.
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
export PIP_NO_CACHE_DIR := 1

.PHONY: setup demo test clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test,export]'
	touch $@

demo: setup
	$(BIN)/qad demo

# one worker per core, one thread each (threads on top of workers would oversubscribe the cores)
test: setup
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -n auto --dist worksteal

clean:
	rm -rf $(VENV) build src/*.egg-info

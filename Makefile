# The two set-up commands of the README: `make demo` and `make test`. Both build .venv first.
VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
# torch's one pin lives in pyproject.toml; installed first, alone, so that pip takes this machine's local CPU build
TORCH := $(shell grep -o 'torch==[0-9.]*' pyproject.toml)
export PIP_NO_CACHE_DIR := 1

.PHONY: setup demo test check browser clean device-check simulator-build simulator-check

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q '$(TORCH)'
	$(BIN)/pip install -q -e '.[test,export,dev]'
	touch $@

demo: setup
	$(BIN)/qad demo

# headless Chromium for the browser checks of tests/test_viewer.py: Debian's chromium, installed through
# apt-get when no chromium/chromium-browser is on PATH (as root, or with sudo); machines without apt-get skip it
browser:
	@if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then :; \
	elif command -v apt-get >/dev/null 2>&1; then \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -q && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q chromium; \
	else echo "make browser: no apt-get here; install Chromium yourself (the browser tests skip without it)"; fi

# one worker per core, one thread each (threads on top of workers would oversubscribe the cores)
test: setup $(if $(shell command -v apt-get),browser)
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -n auto --dist worksteal

# lint, format and type checks (configured in pyproject.toml; the same as .pre-commit-config.yaml). The lint covers
# the tests and research scripts too; the formatter only the package: the tests align their comments in columns
# beside the asserts and write worked values as compact tables, which `ruff format` would reflow (49 files) for no
# check it adds
check: setup
	$(BIN)/ruff check src tests research
	$(BIN)/ruff format --check src
	$(BIN)/mypy src

# The GPU path on one GPU in at most ~8 minutes (src/qad/commands/device_check.py): CUDA-marked tests, bench train and
# efficiency on cuda, 4 minutes of paper-size teacher training on ../shared/data; results in $OUT (else
# runs/device-check). Without CUDA every stage is skipped with the reason. Dry run: DEVICE=cpu (tiny budget).
DEVICE ?= cuda
# (no setup: a GPU machine without network uses the python it has where .venv is absent)
device-check:
	PYTHONPATH=$(CURDIR)/src$${PYTHONPATH:+:$$PYTHONPATH} $(if $(wildcard $(BIN)/python),$(BIN)/python,$(PYTHON)) -m qad.commands.device_check --device $(DEVICE) $(if $(OUT),--out $(OUT),)

# The real Matterport3D Simulator built headless (OSMesa, rendering off) into qad's cache folder, and qad's own
# `MatterSim` package compared with it on every viewpoint of a data root (docs/mattersim.md); not part of `make test`.
# The source is a bare git mirror of peteanderson80/Matterport3DSimulator (MATTERSIM_MIRROR) or a source tree
# (MATTERSIM_SRC); nothing is downloaded. SIM_DATA: the data root (connectivity/ inside). With DUET_MIRROR (a bare
# git mirror of cshizhe/VLN-DUET), DUET's own r2r/env.py also runs on both (tools/duet_env_check.py).
SIM_DATA ?= ../shared/data
simulator-build:
	tools/build_mattersim.sh

simulator-check: setup simulator-build
	OMP_NUM_THREADS=1 $(BIN)/python tools/mattersim_check.py --data $(SIM_DATA)
	$(if $(DUET_MIRROR),$(BIN)/python tools/duet_env_check.py --duet $(DUET_MIRROR) --data $(SIM_DATA),)

clean:
	rm -rf $(VENV) build src/*.egg-info

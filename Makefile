# Two entry points for a fresh clone: `make demo` and `make test`.
# Everything is installed into .venv from the pinned constraints.txt.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# Taichi compiles every kernel once per process; its offline cache keeps that cost to the first run.
export TI_OFFLINE_CACHE_FILE_PATH ?= $(CURDIR)/.cache/taichi
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup demo test clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=23.2"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[dev,sim,rerun,engines,ray]"
	touch $(STAMP)

# sim:0 at the sensor rate with completion on (the first time also renders the room, ~1 min).
demo: $(STAMP)
	$(BIN)/scfusion run sim:0 --rate 30 --overwrite --out runs/demo

# Two worker processes (at most four on bigger machines): 11 min instead of 15 on the 2-core VM.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --maxprocesses 4

clean:
	rm -rf $(VENV) .cache runs

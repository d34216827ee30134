# Two entry points for a fresh clone: `make demo` and `make test`; day to day, `make test-fast` and `make lint`.
# Everything is installed into .venv from the pinned constraints.txt.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# Taichi compiles every kernel once per process; its offline cache keeps that cost to the first run.
export TI_OFFLINE_CACHE_FILE_PATH ?= $(CURDIR)/.cache/taichi
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup demo test test-fast lint clean train-network

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=23.2"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[dev,sim,rerun,engines,ray,odometry,rosbag]"
	touch $(STAMP)

# sim:0 at the sensor rate with completion on (the first time also renders the room, ~1 min).
demo: $(STAMP)
	$(BIN)/scfusion run sim:0 --rate 30 --overwrite --out runs/demo

# Two worker processes (at most four on bigger machines): 11 min instead of 15 on the 2-core VM.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --maxprocesses 4

# Day to day: the same suite less the cases marked `slow` (long end-to-end runs, training, benchmarks),
# under 3 min on the 2-core VM (docs/DEVELOPMENT.md). `make test` still runs them all.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --maxprocesses 4 -m "not slow"

# ruff's lint rules over the tree and mypy over the core, both configured in pyproject.toml (.ci/run runs it
# before the tests). `ruff format` is configured but not enforced: the tree is not formatted with it yet.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

# The CPU-sized network's recipe in one sitting (docs/RESULTS.md, "A network sized for
# this CPU"): sub-maps of 1,500 rooms into data/ (about 20 min on 2 cores; an interrupted run resumes
# from data/submaps_v3/room_cache), then 5,000 steps of plan2d (29 min), a second cosine of 10,000 steps
# from its last weights at half the rate (63 min) and a third stage of 4,000 steps on 48 x 48 crops from
# the second's chosen weights (26 min): 118 min of training on 2 threads on the quiet 2-core VM
# (2026-12-25), 138 with the data. Two threads need the machine to themselves (a step takes up to 10x
# longer while another job runs); beside other work use NET_THREADS=1 (about 160 min of training).
# `make train-network` again continues an interrupted training (--resume).
NET_DATA ?= data/submaps_v3
NET_RUN  ?= data/train/plan2d
NET_FT   ?= data/train/plan2d_ft
NET_C48  ?= data/train/plan2d_c48
NET_THREADS ?= 2
train-network: $(STAMP)
	$(BIN)/scfusion gen-data --rooms 1500 --first-seed 1000 --out $(NET_DATA) --workers 2 --submaps-per-room 8 --no-progress
	$(BIN)/scfusion train $(NET_DATA) --out $(NET_RUN) --arch plan2d --steps 5000 --cosine-steps 5000 --lr 2e-3 \
	  --val-every 500 --val-limit 64 --threads $(NET_THREADS) $(if $(wildcard $(NET_RUN)/last.pt),--resume)
	$(BIN)/scfusion train $(NET_DATA) --out $(NET_FT) --arch plan2d --init $(NET_RUN)/last.pt --steps 10000 \
	  --cosine-steps 10000 --lr 1e-3 --val-every 500 --val-limit 64 --threads $(NET_THREADS) $(if $(wildcard $(NET_FT)/last.pt),--resume)
	$(BIN)/scfusion train $(NET_DATA) --out $(NET_C48) --arch plan2d --init $(NET_FT)/best.pt --steps 4000 \
	  --cosine-steps 4000 --lr 5e-4 --crop 48 --batch-size 4 --accumulation 2 --val-every 500 --val-limit 128 --threads $(NET_THREADS) \
	  $(if $(wildcard $(NET_C48)/last.pt),--resume)

clean:
	rm -rf $(VENV) .cache runs

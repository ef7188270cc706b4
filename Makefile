# The two commands: `make demo` runs the main job, `make test` the whole suite.
# Each creates .venv on first use and installs the pinned requirements into it.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
BENCH_STAMP := $(VENV)/.bench-installed
# d3rlpy pins gymnasium 1.0.0 (ours: 1.4), so the offline-RL peer of bench/offline_peers.py gets a venv of its own
D3RLPY_VENV := bench/.venv-d3rlpy
D3RLPY_STAMP := $(D3RLPY_VENV)/.installed

export RMW_IMPLEMENTATION ?= rmw_fastrtps_cpp
# pytest-xdist workers for `make test` (work stealing): the suite's nodes are separate processes on their own DDS domains,
# mostly waiting on DDS, so three workers keep two cores busy
TEST_WORKERS ?= 3

.PHONY: demo test lint bench clean

$(STAMP): requirements.txt setup.py
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet -r requirements.txt
	$(BIN)/pip install --quiet --no-deps -e .
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m rl_agent.demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist worksteal

lint: $(STAMP)
	$(BIN)/ruff check .

# the benchmark extra on top: pinned peers, then mushroom-rl without its (CUDA torch, old numpy) dependencies
$(BENCH_STAMP): requirements-bench.txt $(STAMP)
	$(BIN)/pip install --quiet -r requirements-bench.txt
	$(BIN)/pip install --quiet --no-deps mushroom-rl==1.10.2
	touch $(BENCH_STAMP)

# d3rlpy 2.8.1 and its pinned dependencies (CPU torch from the wheel store, as requirements.txt), nothing of ours
$(D3RLPY_STAMP): bench/requirements-d3rlpy.txt
	test -x $(D3RLPY_VENV)/bin/python || $(PYTHON) -m venv $(D3RLPY_VENV)
	$(D3RLPY_VENV)/bin/pip install --quiet -r bench/requirements-d3rlpy.txt
	touch $(D3RLPY_STAMP)

# every benchmark, one process each; prints one table and writes bench/results/summary.json
bench: $(BENCH_STAMP) $(D3RLPY_STAMP)
	$(BIN)/python bench/run_all.py

clean:
	rm -rf $(VENV) $(D3RLPY_VENV) build install log *.egg-info

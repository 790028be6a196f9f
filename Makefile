# One venv, one install path. torch is pinned to the CPU build that lies on this machine's disk
# (an open range would pull a multi-GB CUDA build); the package itself asks for a sane range.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-all test-chaos lint clean partitions bench reliability

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "torch==2.13.0"
	$(BIN)/pip install --quiet -e ".[dev]"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/rlguard demo --json demo-summary.json --plot demo-scores.png

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ""

# The fault scenarios alone (also in the default suite).
test-chaos: $(STAMP)
	$(BIN)/python -m pytest -q -m chaos

# Reliability figures against their targets (see benchmarks/reliability.py).
reliability: $(STAMP)
	$(BIN)/python benchmarks/reliability.py --json reliability.json

# Figures, not pass/fail: ratios against a baseline measured in the same run.
bench: $(STAMP)
	$(BIN)/python benchmarks/run.py --json bench.json

lint: $(STAMP)
	$(BIN)/ruff check .

# The shipped partitions: Algorithm 1 (k = 1024) and its scores on 400 clean episodes of the
# shipped victim, references on 200 more, every detector's threshold on another 400 for 0.5%
# false halts per clean episode, the deployed one chosen on synthetic perturbations.
DOMAINS ?= grid cartpole mountaincar acrobot
partitions: $(STAMP)
	mkdir -p out
	for d in $(DOMAINS); do \
	  $(BIN)/rlguard collect --env $$d --episodes 1000 --seed 10000 --out out/$$d-clean.npz --no-progress && \
	  $(BIN)/rlguard fit --data out/$$d-clean.npz --k 1024 --holdout-fraction 0.6 \
	    --target-rate 0.005 --out monitor/partitions/$$d.npz || exit 1; \
	done

clean:
	rm -rf $(VENV) build *.egg-info

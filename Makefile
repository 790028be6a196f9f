# One venv, one install path. torch is pinned to the CPU build that lies on this machine's disk
# (an open range would pull a multi-GB CUDA build); the package itself asks for a sane range.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-all lint clean partitions partitions-any transfer bench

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

# Figures, not pass/fail: ratios against a baseline measured in the same run.
bench: $(STAMP)
	$(BIN)/python benchmarks/bench_scoring.py
	$(BIN)/python benchmarks/bench_bus.py

lint: $(STAMP)
	$(BIN)/ruff check .

# The shipped partitions: Algorithm 1 (k = 1024) and its scores on 400 clean episodes of the
# shipped victim, references on 300 more, every detector's threshold on another 300 for 0.5%
# false halts per clean episode, the deployed one chosen on synthetic perturbations.
DOMAINS ?= grid cartpole mountaincar acrobot
partitions: $(STAMP)
	mkdir -p out
	for d in $(DOMAINS); do \
	  $(BIN)/rlguard collect --env $$d --episodes 1000 --seed 10000 --out out/$$d-clean.npz --no-progress && \
	  $(BIN)/rlguard fit --data out/$$d-clean.npz --k 1024 --holdout-fraction 0.6 \
	    --target-rate 0.005 --out monitor/partitions/$$d.npz || exit 1; \
	done

# Policy-independent partitions (docs/transfer.md): clean episodes of several behaviours of the
# domain (the shipped victim greedy and epsilon-greedy, a partially trained victim in
# simulators/checkpoints/partial/, random play), 1500 episodes in all, fitted with the physics
# score only (dynamics), k = 1024, references on 450 held-out episodes, thresholds on 450 more.
ANY_DIR := simulators/checkpoints/partial
partitions-any: $(STAMP)
	mkdir -p out
	for d in $(DOMAINS); do \
	  ext=$$(ls simulators/checkpoints/$$d.* | sed 's/.*\.//') && \
	  $(BIN)/rlguard collect --env $$d --episodes 500 --seed 40000 --out out/$$d-any-victim.npz --no-progress && \
	  $(BIN)/rlguard collect --env $$d --episodes 600 --seed 41000 --epsilon 0.1 --epsilon 0.3 \
	    --out out/$$d-any-eps.npz --no-progress && \
	  $(BIN)/rlguard collect --env $$d --episodes 300 --seed 42000 --checkpoint $(ANY_DIR)/$$d.$$ext \
	    --epsilon 0 --epsilon 0.1 --epsilon 0.3 --out out/$$d-any-partial.npz --no-progress && \
	  $(BIN)/rlguard collect --env $$d --episodes 100 --seed 43000 --epsilon 1 \
	    --out out/$$d-any-random.npz --no-progress && \
	  $(BIN)/rlguard fit --data out/$$d-any-victim.npz --data out/$$d-any-eps.npz \
	    --data out/$$d-any-partial.npz --data out/$$d-any-random.npz --k 1024 \
	    --holdout-fraction 0.6 --target-rate 0.005 --scores dynamics --policy-independent \
	    --out monitor/partitions/$$d-any.npz || exit 1; \
	done

# Every partition against the shipped victim and the evaluation-only ones (docs/transfer.md).
transfer: $(STAMP)
	$(BIN)/rlguard transfer --json out/transfer.json

clean:
	rm -rf $(VENV) build *.egg-info

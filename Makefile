# One venv, one install path. torch is pinned to the CPU build that lies on this machine's disk
# (an open range would pull a multi-GB CUDA build); the package itself asks for a sane range.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
comma := ,

.PHONY: setup demo test test-all test-chaos lint clean partitions collect-any partitions-any transfer agent-pool pool bench reliability figures render-figures

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet "torch==2.13.0"
	# The optional extras too: their tests (sb3 checkpoints, Minari datasets) run in CI.
	$(BIN)/pip install --quiet -e ".[dev,sb3,minari]"
	touch $(STAMP)

setup: $(STAMP)

# The demo is the open dev profile (no authentication), on loopback only; docs/security.md
# has the secure one.
demo: $(STAMP)
	@echo "make demo: dev profile (no authentication, no access control), bound to 127.0.0.1 only; for the secure profile see docs/security.md"
	$(BIN)/rlguard demo --json demo-summary.json --plot demo-scores.png

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

test-all: $(STAMP)
	$(BIN)/python -m pytest -q -m ""

# The fault scenarios (killed, frozen and restarted processes, fuzz): timing-sensitive on a
# loaded machine, so kept out of the default suite; the figures are benchmarks/reliability.py's.
test-chaos: $(STAMP)
	$(BIN)/python -m pytest -q -m chaos

# Reliability figures against their targets (see benchmarks/reliability.py).
reliability: $(STAMP)
	$(BIN)/python benchmarks/reliability.py --json reliability.json

# Figures, not pass/fail: ratios against a baseline measured in the same run.
bench: $(STAMP)
	$(BIN)/python benchmarks/run.py --json bench.json

# Every figure README.md and docs/ publish (evaluation/figure_registry.py), each into
# docs/figures/<name>.json with its meta, then the tables rendered from them. Long (about two
# hours on 2 cores: `python -m rlguard.evaluation.figures list`); not in CI, which checks only that
# the committed tables equal the rendering of the committed JSON (tests/unit/test_figures.py).
# FIGURES=name1,name2 makes only those.
figures: $(STAMP)
	$(BIN)/python -m rlguard.evaluation.figures make $(subst $(comma), ,$(FIGURES))

render-figures: $(STAMP)
	$(BIN)/python -m rlguard.evaluation.figures render

lint: $(STAMP)
	$(BIN)/ruff check .

# The shipped partitions: Algorithm 1 (k = 1024) on 400 clean episodes of the shipped victim
# (the forward model trains on 320, its regional scales come from the other 80), references on
# 533 more, the deployed detector chosen on synthetic perturbations of 534 others, and every
# detector's threshold for 0.5% false halts per clean episode, with its 95% rate bound, on the
# last 533, which the choice never saw (monitor/fitting.py).
DOMAINS ?= grid cartpole mountaincar acrobot
partitions: $(STAMP)
	mkdir -p out
	for d in $(DOMAINS); do \
	  $(BIN)/rlguard collect --env $$d --episodes 2000 --seed 10000 --out out/$$d-clean.npz --no-progress && \
	  $(BIN)/rlguard fit --data out/$$d-clean.npz --k 1024 --holdout-fraction 0.8 \
	    --target-rate 0.005 --out monitor/partitions/$$d.npz || exit 1; \
	done

# Policy-independent partitions (docs/transfer.md): clean episodes of several behaviours of the
# domain: 1 the shipped victim greedy (400), 2 epsilon-greedy at 0.1 and 0.3 (400), 3 the same
# with random actions held for 10 steps on average (300), 4 a partially trained victim in
# simulators/checkpoints/partial/ greedy and epsilon-greedy (200), 5 random play with actions
# held for 20 steps (200), 6 epsilon 0.3 and random play with each episode's mean hold drawn in
# 1..100 steps (300), 7 the victim greedy and at epsilon 0.3 (holds 1..100) from starts spread
# around the states parts 1-5 visited (300). Every part is collected for every domain; a domain's
# shipped partition is fitted on the parts in ANY_PARTS_<domain> (parts 6-7 only where they
# lowered the false halts of unseen agents, docs/transfer.md). Fitted with the physics scores only
# (dynamics, and physics, dynamics pooled with displacement, where moves are discrete: the grid),
# k = 1024, 40% of the episodes for the fit, the rest for references (a third), the
# choice of the deployed rule (half the others) and thresholds (the last), for 0.5% false halts
# per clean episode.
ANY_PARTS_grid := 1 2 3 4 5
ANY_PARTS_cartpole := 1 2 3 4 5
ANY_PARTS_mountaincar := 1 2 3 4 5
ANY_PARTS_acrobot := 1 2 3 4 5 6 7
ANY_DIR := simulators/checkpoints/partial
COLLECT := $(BIN)/rlguard collect --no-progress
collect-any: $(STAMP)
	mkdir -p out
	for d in $(DOMAINS); do \
	  ext=$$(ls simulators/checkpoints/$$d.* | sed 's/.*\.//') && \
	  $(COLLECT) --env $$d --episodes 400 --seed 40000 --out out/$$d-any-1.npz && \
	  $(COLLECT) --env $$d --episodes 400 --seed 41000 --epsilon 0.1 --epsilon 0.3 \
	    --out out/$$d-any-2.npz && \
	  $(COLLECT) --env $$d --episodes 300 --seed 42000 --epsilon 0.1 --epsilon 0.3 --hold 10 \
	    --out out/$$d-any-3.npz && \
	  $(COLLECT) --env $$d --episodes 200 --seed 43000 --checkpoint $(ANY_DIR)/$$d.$$ext \
	    --epsilon 0 --epsilon 0.1 --epsilon 0.3 --out out/$$d-any-4.npz && \
	  $(COLLECT) --env $$d --episodes 200 --seed 44000 --epsilon 1 --hold 20 \
	    --out out/$$d-any-5.npz && \
	  $(COLLECT) --env $$d --episodes 300 --seed 45000 --epsilon 0.3 --epsilon 1 --hold 1:100 \
	    --out out/$$d-any-6.npz && \
	  $(COLLECT) --env $$d --episodes 300 --seed 47000 --epsilon 0 --epsilon 0.3 --hold 1:100 \
	    $$(for i in 1 2 3 4 5; do echo --start-from out/$$d-any-$$i.npz; done) \
	    --out out/$$d-any-7.npz || exit 1; \
	done

partitions-any: collect-any
	$(foreach d,$(DOMAINS),$(BIN)/rlguard fit $(foreach i,$(ANY_PARTS_$(d)),--data out/$(d)-any-$(i).npz) \
	  --k 1024 --holdout-fraction 0.6 --target-rate 0.005 --scores physics,dynamics --policy-independent \
	  --out monitor/partitions/$(d)-any.npz &&) true

# Every partition against the shipped victim and the evaluation-only ones (docs/transfer.md).
transfer: $(STAMP)
	$(BIN)/rlguard transfer --json out/transfer.json

# The validation and test agent pools from scratch (trains stable-baselines3 agents: minutes).
agent-pool: $(STAMP)
	$(BIN)/pip install --quiet -e ".[sb3]"
	rm -rf simulators/checkpoints/pool
	OMP_NUM_THREADS=1 $(BIN)/python benchmarks/agent_pool.py

# The shipped partitions beside both agent pools, each pool reported apart (docs/agent-pool.md).
pool: $(STAMP)
	$(BIN)/rlguard pool $(foreach d,$(DOMAINS),--partition monitor/partitions/$(d).npz \
	  --partition monitor/partitions/$(d)-any.npz) --json out/pool.json --png out/pool.png

clean:
	rm -rf $(VENV) build *.egg-info

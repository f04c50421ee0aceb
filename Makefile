# Two commands do all the set-up on a fresh clone:
#   make train   creates .venv, installs td3lab pinned by constraints.txt, runs the main job
#                (the paper's comparison; rerun it to carry on after a stop)
#   make test    same set-up, then the test suite
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# The main job: the paper's comparison, its five presets over three seeds, then the report.
ALGOS ?= ddpg,td3-1c,td3,td3-3c,td3-new-layers
SEEDS ?= 0,1,2
ENV ?= BipedalWalker-v3
STEPS ?= 1000000
OUT ?= runs/paper
# Trainings at a time, each with cores / WORKERS threads; auto: up to one training per
# core, as many as fit in memory, one on a GPU (measured: docs/speed.md, "Trainings side by
# side").
WORKERS ?= auto
# auto: a preset's seeds train as one population where that is faster (a GPU);
# on: always; off: one training per run (docs/populations.md).
POPULATION ?= auto

.PHONY: install train test lint bench clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -c constraints.txt -e '.[dev]'
	touch $(STAMP)

# Rerunning skips finished runs and resumes unfinished ones from their checkpoints.
# The report is written also when a run failed or diverged (compare exits 1; a rerun skips
# a diverged run and exits 1 again), not after a refusal (2) or an interrupt.
train: $(STAMP)
	$(BIN)/td3lab compare --algos $(ALGOS) --seeds $(SEEDS) --env $(ENV) \
		--total-steps $(STEPS) --out $(OUT) --workers $(WORKERS) --population $(POPULATION); \
	status=$$?; if [ $$status -le 1 ]; then $(BIN)/td3lab report $(OUT) || exit $$?; fi; \
	exit $$status

# The tests use one thread each (tests/conftest.py), so one worker per core; a test file's
# tests stay in one worker only where they share a module fixture (xdist_group); the
# session fixture `reference` (a few seconds) is trained once per worker.
test: $(STAMP)
	$(BIN)/python -m pytest -n auto --dist loadgroup --durations=15

# The speed benchmark (docs/speed.md): about 7-10 minutes, results in bench/results/.
bench: $(STAMP)
	$(BIN)/python bench/run.py

lint: $(STAMP)
	$(BIN)/ruff check src tests bench
	$(BIN)/ruff format --check src tests bench
	$(BIN)/lint-imports

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info

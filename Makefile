# Entry points (see README):
#   make reproduce   set up .venv and run the paper's Franka experiment -> results/
#   make test        set up .venv and run lint + the test suite (what CI runs)
#   make test-slow   the slow studies: the Panda compile/export tests, the quick
#                    reproduction's claims, the spawned-worker evaluation, ...
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= results
# the committed results/ include the tuned method (`torchcbf tune`, results/tuning)
REPRODUCE_ARGS ?= --params results/tuning/tuned.pt

.PHONY: setup reproduce test test-slow lint benchmark

$(BIN)/python:
	$(PY) -m venv $(VENV)

# torch first, pinned to the CPU build; the project's `torch>=2.4` is then satisfied.
# The optional extras [rl] (torchcbf.envs) and [ray] are installed too: CI tests them.
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e ".[dev,rl,ray]"
	touch $@

setup: $(VENV)/.installed

reproduce: setup
	$(BIN)/torchcbf reproduce --out $(OUT) $(REPRODUCE_ARGS)

lint: setup
	$(BIN)/ruff check torchcbf tests scripts

# --durations: the slowest tests are listed, so a CI run that grows shows where.
test: setup lint
	$(BIN)/python -m pytest -q --durations=15
	TORCHCBF_SMOKE_TEST=1 $(BIN)/python -m pytest -q --nbmake notebooks -p no:cacheprovider -o addopts=""

test-slow: setup
	$(BIN)/python -m pytest -q -m slow --durations=15

# The CBFpy peer's own environment (.peer-venv, git-ignored) for the side-by-side
# comparison of docs/peer_problem.md.
.PHONY: peer-venv
peer-venv:
	$(PY) scripts/peer/setup_peer.py

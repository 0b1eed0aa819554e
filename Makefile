# Two commands that work on a fresh machine (they create .venv themselves):
#   make run    — the main job on a small default
#   make test   — the test suite
# torch is installed first and pinned to the CPU build on this machine's disk; a looser pin
# would pull a multi-GB CUDA build.

PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed-$(shell cat pyproject.toml | sha1sum | cut -c1-12)

.PHONY: setup run test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e ".[dev,sweeps,ray]"
	rm -f $(VENV)/.installed-*
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	WANDB_MODE=offline $(BIN)/pimbot-rl reproduce --quick

test: $(STAMP)
	$(BIN)/lint-imports --no-cache
	WANDB_MODE=offline $(BIN)/python -m pytest -q -n 2 --durations=15 tests pimbot_rl --doctest-modules

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_envs.py

clean:
	rm -rf $(VENV) runs .pytest_cache

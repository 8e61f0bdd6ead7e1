# Quickstart: `make demo` and `make test` work on a fresh machine (they create .venv).
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip
# torch must come from the local CPU build *before* stable-baselines3 asks for it,
# otherwise pip resolves a multi-GB CUDA build.
TORCH  := torch==2.13.0

.PHONY: demo paper test check bench install install-train install-dev clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(PIP) install --quiet -e .
	touch $@

$(VENV)/.installed-train: pyproject.toml | $(BIN)/python
	$(PIP) install --quiet "$(TORCH)"
	$(PIP) install --quiet -e ".[train]"
	touch $@

$(VENV)/.installed-dev: pyproject.toml | $(BIN)/python
	$(PIP) install --quiet "$(TORCH)"
	$(PIP) install --quiet -e ".[dev]"
	touch $@

install: $(VENV)/.installed
install-train: $(VENV)/.installed-train
install-dev: $(VENV)/.installed-dev

# the main job: certificate of the default map, PPO with and without the shield, evaluation,
# runs/demo/report.md (about 2.5 min on 2 cores after setup)
demo: $(VENV)/.installed-train
	$(BIN)/python -m training.demo

# the paper's figures and numbers (out/paper/results.md, about 30 s)
paper: $(VENV)/.installed
	$(BIN)/python -m followset paper --out out/paper

# two workers (the machine's 2 cores; one file per worker, so module fixtures are built once), and the slowest
# tests listed: the suite is ~33 min on one core since the proved tail (issue #12)
test: $(VENV)/.installed-dev
	$(BIN)/python -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder --durations=25

# day-to-day: the fast subset (everything but the tests marked slow in tests/conftest.py), under 2 min
check: $(VENV)/.installed-dev
	$(BIN)/python -m pytest -q -m "not slow"

# the safe-RL benchmark of issue #14 (training/configs/benchmark_small.yaml: 24 cells, <= 30 min on 2 cores);
# report, figures and tables in benchmarks/results/safe_rl/, run folders (model weights) in runs/benchmark_small/
.PHONY: benchmark-rl
benchmark-rl: $(VENV)/.installed-train
	$(BIN)/python -m training.benchmark training/configs/benchmark_small.yaml --jobs 2 \
		--out benchmarks/results/safe_rl --runs-dir runs/benchmark_small

bench: $(VENV)/.installed-dev
	$(BIN)/python benchmarks/bench_followset.py
	$(BIN)/python benchmarks/bench_shield.py

clean:
	rm -rf $(VENV) out runs .pytest_cache .hypothesis

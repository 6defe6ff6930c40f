# One entry point for set-up, the main job and the tests. Every target creates the local
# virtual environment (.venv) on first use, so a fresh machine needs only Python 3.11 and make.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
OUT ?= runs

.PHONY: demo test test-marked test-slow test-all ci lint format docs reproduce bench bench-dynamics bench-teleop teleop browser clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[dev,docs]"
	touch $(STAMP)

## The main job: a batched evaluation sweep of 4096 random scenarios on the default robot and gains.
demo: $(STAMP)
	$(BIN)/jaxmobman sweep --n 4096 --seed 0 --out $(OUT)/demo

## The paper's figures (speed set-point filtering, planar view) in $(OUT)/reproduce.
reproduce: $(STAMP)
	$(BIN)/jaxmobman reproduce --out $(OUT)/reproduce

## Throughput of the batched rollout vs NumPy and a Python loop (runs/bench.json).
bench: $(STAMP)
	$(BIN)/jaxmobman bench --out $(OUT)/bench.json

## Throughput of the dynamics tiers: MJX vs C MuJoCo vs open-loop mujoco.rollout (runs/bench_dynamics.json).
bench-dynamics: $(STAMP)
	$(BIN)/python benchmarks/dynamics.py --out $(OUT)/bench_dynamics.json

## Live teleoperation in the browser: http://127.0.0.1:8765/
teleop: $(STAMP)
	$(BIN)/jaxmobman teleop

## Latency of the live loop (runs/bench_teleop.json).
bench-teleop: $(STAMP)
	$(BIN)/python benchmarks/teleop_latency.py --out $(OUT)/bench_teleop.json

## Debian's Chromium, which the browser test drives (installed once, with apt; root or sudo).
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; else SUDO=sudo; fi; \
	  echo "installing Debian's chromium for the browser test"; \
	  $$SUDO apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -q chromium >/dev/null; }

## Lint and the default test suite (the README's command): every case but the slow ones and the
## expensive groups (MJX compiles, notebooks, the wheel build, Chromium), which `make test-marked`
## runs. One worker more than the cores: the tests spend much of their time compiling (one core
## each) and waiting on subprocesses, so a third worker on two cores keeps both busy.
TEST_WORKERS ?= $(shell $(PYTHON) -c "import os; print(len(os.sched_getaffinity(0)) + 1)")
MARKED := mjx or notebook or packaging or browser
PYTEST := $(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=10
test: $(STAMP) lint
	$(PYTEST) -m "not slow and not ($(MARKED))"

## The expensive groups: MJX compiles, the notebooks, the wheel build and install, the browser.
test-marked: $(STAMP) browser
	$(PYTEST) -m "not slow and ($(MARKED))"

## The slow cases only.
test-slow: $(STAMP) browser
	$(PYTEST) -m slow

## Every case, in one run.
test-all: $(STAMP) lint browser
	$(PYTEST)

## What CI runs (.ci/run): every group and the documentation site.
ci: test test-marked test-slow docs

## The import-linter layers contract ([tool.importlinter] in pyproject.toml) and ruff.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports --no-cache

## The documentation site in docs/_build/html, warnings as errors (the notebooks executed small).
docs: $(STAMP)
	$(BIN)/sphinx-build -W --keep-going -b html -q docs docs/_build/html

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache docs/_build docs/studies/notebooks docs/reference/api

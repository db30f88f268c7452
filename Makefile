# One command per job; each does its own set-up (a virtual environment in .venv).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# A machine without an NVIDIA GPU gets the CPU build of torch from PyTorch's CPU index (small, fast
# set-up; pip's find-links are still honoured, so local wheel folders work); a GPU machine gets the
# default (CUDA) build from PyPI. Override with `make setup TORCH_SPEC=...`.
TORCH_SPEC ?= torch>=2.4
HAS_GPU := $(shell command -v nvidia-smi >/dev/null 2>&1 && echo yes)

.PHONY: help setup train test test-all bench lint clean-outputs

help: ## show this help
	@grep -E '^[a-zA-Z_-]+:.*?## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*?## "}; {printf "%-14s %s\n", $$1, $$2}'

# the core: torch and what the main job uses (make train); the extras come with `make setup`
$(BIN)/.core: pyproject.toml
	$(PY) -m venv $(VENV)
ifeq ($(HAS_GPU),yes)
	$(BIN)/pip install -q "$(TORCH_SPEC)"
else
	# torch alone from the CPU index (its own dependencies come from PyPI with the project below)
	PIP_CONFIG_FILE=/dev/null $(BIN)/pip install -q --no-deps --retries 0 --timeout 15 \
		--index-url https://download.pytorch.org/whl/cpu "$(TORCH_SPEC)" || $(BIN)/pip install -q "$(TORCH_SPEC)"
endif
	$(BIN)/pip install -q -e .
	touch $@

# the test tools and every extra the tests exercise (the README's extras table says what each is for)
$(BIN)/.installed: $(BIN)/.core
	$(BIN)/pip install -q -e ".[dev,tensorboard,wandb,deepspeed,export,submitit,parallel,geo]"
	touch $@

setup: $(BIN)/.installed ## create .venv and install gageo with its dev tools and extras

train: $(BIN)/.core ## the main job: train tiny GAGeo on SynthCity, validate, test, print the metrics table
	$(BIN)/python src/train.py $(ARGS)

# the test files shared between two pytest-xdist workers (one file stays in one worker, so its module
# fixtures are built once), one torch thread each: on a 2-core machine both cores stay busy through the
# single-threaded parts (subprocess runs, data generation) instead of one
TEST_PARALLEL ?= -n 2 --dist loadfile

test: setup ## run the test suite (fast set; slow tests with `make test-all`)
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q $(TEST_PARALLEL) $(ARGS)

test-all: setup ## run every test, slow ones included
	$(BIN)/python -m pytest -q -m "not gpu" $(ARGS)

bench: setup ## run all benchmarks and print the tables (written under outputs/benchmarks)
	$(BIN)/python benchmarks/run_all.py $(ARGS)

lint: setup ## ruff
	$(BIN)/ruff check src tests benchmarks

clean-outputs: ## remove everything runs wrote
	find outputs -mindepth 1 ! -name .gitignore -exec rm -rf {} +

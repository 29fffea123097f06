# `make test` builds a fresh virtual environment, installs ualpr with its test extras, runs the tests.
PYTHON ?= python3
VENV ?= .venv
TORCH_VERSION ?= 2.13.0
BIN := $(VENV)/bin
# ualpr lives in the venv, not on PATH: said after the targets that make it
ON_PATH := ualpr is installed in $(VENV)/: run 'source $(VENV)/bin/activate' to type ualpr (or call $(BIN)/ualpr)

.PHONY: venv test test-slow fuzz lint bench demo readme clean
DEMO_OUT ?= runs/demo
# `make fuzz`: the whole fuzz suite (tests/fuzz) at a profile, failing below its minimum of
# generated cases. Measured on 2 cores shared with other work: full ~37,000 cases in ~2 min
# (minimum 20,000), ci ~9,900 in ~35 s (minimum 5,000); `make test` runs the same tests with the
# fast profile (~830 cases, ~6 s).
FUZZ_PROFILE ?= full
FUZZ_MIN_full := 20000
FUZZ_MIN_ci := 5000

venv:
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==$(TORCH_VERSION)
	$(BIN)/pip install -q -e '.[test]'
	@echo "$(ON_PATH)"

test: venv
	$(BIN)/ruff check src tests benchmarks tools
	$(BIN)/lint-imports
	$(BIN)/pytest

fuzz: $(BIN)/ualpr
	UALPR_FUZZ=$(FUZZ_PROFILE) UALPR_FUZZ_MIN_CASES=$(FUZZ_MIN_$(FUZZ_PROFILE)) \
		$(BIN)/pytest tests/fuzz -m fuzz -p no:cacheprovider --durations=5

# Slow end-to-end checks; `.ci/run` runs them after `make test`, reusing its environment.
test-slow:
	$(BIN)/pytest -m slow --durations=10

# The main job: a fresh environment, then the demo benchmark on generated worlds (resumable).
demo: $(BIN)/ualpr
	$(BIN)/ualpr benchmark --config configs/benchmark/demo.yaml --out $(DEMO_OUT)
	@echo "$(ON_PATH)"

$(BIN)/ualpr:
	$(MAKE) venv

# Performance scripts; each prints its figures and ends with one line of JSON.
bench:
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

# Style, and the one-way layers of docs/architecture.md (import-linter contracts in pyproject.toml).
lint:
	$(BIN)/ruff check src tests benchmarks tools
	$(BIN)/lint-imports

# The README's and docs' result sections, from the committed demo results (docs/results/demo.json,
# a copy of a demo run's OUT/results.json: `cp runs/demo/results.json docs/results/demo.json`).
readme:
	$(BIN)/python tools/render_docs.py

clean:
	rm -rf $(VENV) build *.egg-info

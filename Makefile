# Two entry points for a fresh machine: `make demo` (main job) and `make test` (test suite).
# Each creates .venv when missing and installs the project into it.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_CONFIG ?= configs/sim/paper_model_tunnel.yaml
DEMO_OUT ?= runs/paper_model_tunnel

.PHONY: demo test typecheck test-fast lint setup clean

setup: $(STAMP)

$(STAMP): pyproject.toml tools/ensure_system_deps.sh
	bash tools/ensure_system_deps.sh
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/tunnelgraph run $(DEMO_CONFIG) --out $(DEMO_OUT)

# What CI runs: lint, types, then the whole suite.
test: lint typecheck
	$(BIN)/python -m pytest -n 2 -q --durations=25

# The fast loop: everything but the tests marked slow (full pipeline runs, rendering).
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check src tests tools
	$(BIN)/ruff format --check src tests tools

typecheck: $(STAMP)
	$(BIN)/mypy src

clean:
	rm -rf $(VENV) runs

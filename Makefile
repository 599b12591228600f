# formula-mpc: the two set-up commands of the README, and a few helpers.
#   make demo   create .venv, install, run the main job: the paper's experiment, quick preset
#               (writes runs/quick: results.csv, table1.md, deadlock.md, figures/)
#   make test   create .venv, install with the dev, train and dist extras (torch 2.13.0
#               CPU first), run ruff and the whole test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
TORCH  := torch==2.13.0

.PHONY: demo test lint bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

demo: $(BIN)/python
	$(BIN)/pip install --quiet -e ".[dist]"
	$(BIN)/formula reproduce --preset quick --out runs/quick

test: $(BIN)/python
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e ".[dev,train,dist]"
	$(BIN)/ruff check src tests benchmarks examples scripts
	@$(BIN)/python -m pytest -q -n 2; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing"; exit 1; fi; exit $$rc

lint: $(BIN)/python
	$(BIN)/ruff check src tests benchmarks examples scripts
	$(BIN)/ruff format --check src tests benchmarks examples scripts

bench: $(BIN)/python
	$(BIN)/pip install --quiet -e ".[dev]"
	$(BIN)/python benchmarks/bench_mpc.py

clean:
	rm -rf $(VENV) runs build *.egg-info src/*.egg-info

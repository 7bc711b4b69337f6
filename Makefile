PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
KERNELS := $(VENV)/.kernels

.PHONY: run test bench broad lint clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e '.[test,bench]'
	touch $(STAMP)

# the compiled kernels, ahead of time (isptrack kernels --build: no numba in the daemon at run time); where
# it cannot be built the daemon runs numba's JIT or numpy, and says so
$(KERNELS): $(STAMP) $(wildcard isptrack/kernels/*.py)
	$(BIN)/isptrack kernels --build --if-possible
	touch $(KERNELS)

run: $(STAMP) $(KERNELS)
	$(BIN)/isptrackd --config config.toml

test: $(STAMP) $(KERNELS)
	$(BIN)/python -m pytest -q -n 2 -m 'not serial' tests
	$(BIN)/python -m pytest -q -m serial tests

bench: $(STAMP) $(KERNELS)
	@for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

broad: $(STAMP)
	$(BIN)/python bench/broad.py

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info isptrack/kernels/_aot_*

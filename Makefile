PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
KERNELS := $(VENV)/.kernels

.PHONY: run test bench broad lint clean bytecode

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

# the sources' bytecode, as an installed service has it (pip compiles what it installs): without it, where
# PYTHONDONTWRITEBYTECODE is set or the tree is read-only, every start compiles them again (~0.1 s)
bytecode: $(STAMP)
	@$(BIN)/python -m compileall -q -j 0 isptrack service

run: $(STAMP) $(KERNELS) bytecode
	$(BIN)/isptrackd --config config.toml

test: $(STAMP) $(KERNELS) bytecode
	$(BIN)/python -m pytest -q -n 2 -m 'not serial' tests
	$(BIN)/python -m pytest -q -m serial tests

bench: $(STAMP) $(KERNELS) bytecode
	@for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

broad: $(STAMP)
	$(BIN)/python bench/broad.py

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) build *.egg-info isptrack/kernels/_aot_*

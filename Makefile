# cubelog: `make demo` and `make test` set everything up from scratch (a .venv from PyPI).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
OUT    := demo-out

.PHONY: demo test lint bench clean venv

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $@

venv: $(VENV)/.installed

## demo: simulate Experiment 1 (hover-com) and print its summary
demo: venv
	mkdir -p $(OUT)
	$(BIN)/cubelog simulate --scenario hover-com --seed 1 --out $(OUT)/hover-com.mcap

## test: the whole test suite
test: venv
	$(BIN)/python -m pytest -q

## lint: ruff and mypy
lint: venv
	$(BIN)/ruff check cubelog tests benchmarks
	$(BIN)/mypy

## bench: the benchmarks (figures printed, last line JSON)
bench: venv
	$(BIN)/python benchmarks/bench_sim.py

clean:
	rm -rf $(OUT) .pytest_cache .mypy_cache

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
	$(BIN)/python -m cubelog.precompile  # numba's compile cache, so the first command is warm
	touch $@

venv: $(VENV)/.installed

## demo: simulate Experiment 1 (hover-com), replay the ESC on its log (estimate beside truth),
## compare the estimators, and write report.html and report.pdf
demo: venv
	mkdir -p $(OUT)
	$(BIN)/cubelog simulate --scenario hover-com --seed 1 --out $(OUT)/hover-com.mcap
	$(BIN)/cubelog replay $(OUT)/hover-com.mcap --check --out $(OUT)/hover-com-esc.cubelog
	$(BIN)/cubelog compare $(OUT)/hover-com.mcap --estimators esc,kf,ekf,batch,ident --out $(OUT)/compare.cubelog
	$(BIN)/cubelog report $(OUT)/hover-com.mcap $(OUT)/compare.cubelog -o $(OUT)/report.html
	$(BIN)/cubelog report $(OUT)/hover-com.mcap $(OUT)/compare.cubelog -o $(OUT)/report.pdf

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
	$(BIN)/python benchmarks/bench_replay.py
	$(BIN)/python benchmarks/bench_parse.py
	$(BIN)/python benchmarks/bench_estimators.py
	$(BIN)/python benchmarks/bench_report.py

## clean: outputs, tool caches and numba's compile cache (numba does not notice edits in
## functions a cached kernel calls from another module: clean after changing cubelog/model;
## `.venv/bin/python -m cubelog.precompile` builds the cache again)
clean:
	rm -rf $(OUT) .pytest_cache .mypy_cache
	find cubelog -name '*.nbi' -delete -o -name '*.nbc' -delete

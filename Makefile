# The two commands: `make demo` and `make test`. Every target bootstraps .venv itself.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

export MPLBACKEND := Agg

.PHONY: venv test test-fast demo bench lint format clean

venv: $(STAMP)

# Re-installs only when pyproject.toml changed (editable install: code edits need nothing).
$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@# compile the numba kernels once (cached beside the sources): ~30 s here, not in every first run
	$(BIN)/lineslam demo --steps 3 --workers 1 --quiet --out $(VENV)/warm-up > /dev/null
	@touch $(STAMP)

test: venv
	$(BIN)/python -m pytest

# everything but the tests marked slow (Monte Carlo statistics, whole-scenario runs)
test-fast: venv
	$(BIN)/python -m pytest -m "not slow"

demo: venv
	$(BIN)/lineslam demo

bench: venv
	$(BIN)/python benchmarks/bench_features.py
	$(BIN)/python benchmarks/bench_line_honesty.py
	$(BIN)/python benchmarks/bench_cpp_extractor.py $(if $(LLE_SOURCE),--source $(LLE_SOURCE))
	$(BIN)/python benchmarks/bench_sensors.py
	$(BIN)/python benchmarks/bench_protocol.py
	$(BIN)/python benchmarks/bench_online.py
	$(BIN)/python benchmarks/bench_live.py
	$(BIN)/python benchmarks/bench_slam.py
	$(BIN)/python benchmarks/bench_graph.py
	$(BIN)/python benchmarks/bench_replay.py
	$(BIN)/python benchmarks/bench_raw_logs.py
	$(BIN)/python benchmarks/bench_reference_noise.py
	$(BIN)/python benchmarks/bench_front_end.py
	$(BIN)/python benchmarks/bench_sparse_logs.py
	$(BIN)/python benchmarks/bench_map.py
	$(BIN)/python benchmarks/bench_compare.py

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: venv
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench experiments experiments-quick clean

$(BIN)/sqp-formation: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	@touch $@

demo: $(BIN)/sqp-formation
	$(BIN)/sqp-formation run obstacle --plot demo.png --json demo.json
	@echo "wrote demo.png and demo.json"

test: $(BIN)/sqp-formation
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/pytest -q

bench: $(BIN)/sqp-formation
	mkdir -p out/bench
	$(BIN)/sqp-formation bench obstacle --horizon 10 --horizon 20 --horizon 40 --horizon 60 \
		--horizon 70 --repeats 10 --json out/bench/horizon.json --markdown out/bench/horizon.md
	$(BIN)/sqp-formation bench circle --robots 8,16,32,64 --repeats 1 \
		--json out/bench/robots.json --markdown out/bench/robots.md
	$(BIN)/sqp-formation bench swap4 --horizon 20 --repeats 3 --json out/bench/osqp.json \
		--markdown out/bench/osqp.md
	$(BIN)/sqp-formation bench swap4 --horizon 20 --repeats 1 --solver clarabel \
		--json out/bench/clarabel.json --markdown out/bench/clarabel.md
	$(BIN)/sqp-formation compare swap4 --json out/bench/compare_swap4.json \
		--plot out/bench/compare_swap4.png | tee out/bench/compare_swap4.txt
	cat out/bench/*.md

# The thesis's evaluation (sims/sweeps/full.toml: 6450 trials, about 45 min on 2 cores).
# Resumable: run it again after an interruption and it finishes what is missing; delete
# out/experiments/full.csv to start over.
experiments: $(BIN)/sqp-formation
	$(BIN)/sqp-formation sweep full --results out/experiments/full.csv
	$(BIN)/sqp-formation report out/experiments/full.csv --out out/experiments/full

experiments-quick: $(BIN)/sqp-formation
	rm -f out/experiments/quick.csv
	$(BIN)/sqp-formation sweep quick --results out/experiments/quick.csv
	$(BIN)/sqp-formation report out/experiments/quick.csv --out out/experiments/quick

clean:
	rm -rf $(VENV) demo.png demo.json out

PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench clean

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
	$(BIN)/sqp-formation bench obstacle --json bench.json

clean:
	rm -rf $(VENV) demo.png demo.json bench.json

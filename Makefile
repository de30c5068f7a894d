PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test lint bench experiments experiments-quick check-core clean relaxation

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
	$(BIN)/pytest -q -m slow  # the long experiments plain pytest leaves out (about 1 min)

bench: $(BIN)/sqp-formation
	mkdir -p out/bench
	$(BIN)/sqp-formation bench obstacle --horizon 10 --horizon 20 --horizon 40 --horizon 60 \
		--horizon 70 --repeats 10 --json out/bench/horizon.json --markdown out/bench/horizon.md
	$(BIN)/sqp-formation bench circle --robots 8,16,32,64,128,256 --repeats 1 --workers 2 \
		--json out/bench/robots.json --markdown out/bench/robots.md
	$(BIN)/sqp-formation bench swap4 --horizon 20 --repeats 3 --json out/bench/osqp.json \
		--markdown out/bench/osqp.md
	$(BIN)/sqp-formation bench swap4 --horizon 20 --repeats 3 --solver piqp \
		--json out/bench/piqp.json --markdown out/bench/piqp.md
	$(BIN)/sqp-formation bench swap4 --horizon 20 --repeats 3 --solver osqp+piqp \
		--json out/bench/handover.json --markdown out/bench/handover.md
	$(BIN)/sqp-formation bench obstacle --horizon 20 --repeats 10 --solver osqp+piqp \
		--json out/bench/handover_obstacle.json --markdown out/bench/handover_obstacle.md
	$(BIN)/sqp-formation bench swap4 --horizon 20 --repeats 1 --solver clarabel \
		--json out/bench/clarabel.json --markdown out/bench/clarabel.md
	$(BIN)/sqp-formation bench swap4 --horizon 20 --repeats 3 --baseline casadi \
		--json out/bench/casadi.json --markdown out/bench/casadi.md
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

# The built-in relaxation sweep (sims/sweeps/relaxation.toml, issue 19; docs/tuning.md):
# hard / soft per class x l1 x l2 on swap4, narrow_passage, obstacle, pentagon, circle16,
# with its tune report (table, Pareto front, plot) in out/relaxation. Resumable: run it
# again after an interruption; delete out/relaxation/relaxation.csv to start over.
relaxation: $(BIN)/sqp-formation
	$(BIN)/sqp-formation tune --sweep relaxation --results out/relaxation/relaxation.csv \
		--out out/relaxation

# The controller alone (issue 15): `pip install .` without extras into a fresh venv, then a
# closed loop that must run without matplotlib, cvxpy or qpsolvers, and the CLI's `run`.
# Run from inside the venv's folder so that the installed package is imported, not ./.
CORE_VENV := build/check-core

define CHECK_CORE_PY
import importlib, math, sys
for name in ("matplotlib", "cvxpy", "qpsolvers"):
    try:
        importlib.import_module(name)
    except ImportError:
        continue
    sys.exit(f"check-core: {name} is installed, but the core install must not pull it in")
import numpy as np
import sqp_formation
from sqp_formation import ControllerConfig, Obstacle, SQPController
assert "site-packages" in sqp_formation.__file__, sqp_formation.__file__
goal, centre, radius = (4.0, 0.0, 0.0), (2.0, 0.05), 0.5
robot = SQPController(ControllerConfig(), goal=goal)
obstacles = [Obstacle(position=centre, radius=radius)]
state = np.zeros(3)
for k in range(100):
    result = robot.step(state, obstacles)
    assert result.fallback is None, f"step {k}: fallback {result.fallback}"
    state = robot.model.step(state, result.command)
    assert math.dist(state[:2], centre) > radius, f"step {k}: inside the obstacle"
    if math.dist(state[:2], goal[:2]) < 0.1:
        break
else:
    sys.exit("check-core: the robot did not reach its goal in 100 steps")
print(f"check-core: reached the goal in {k + 1} steps; matplotlib, cvxpy, qpsolvers absent")
endef
export CHECK_CORE_PY

check-core:
	rm -rf $(CORE_VENV)
	$(PYTHON) -m venv $(CORE_VENV)
	$(CORE_VENV)/bin/pip install --quiet .
	cd $(CORE_VENV) && bin/python -c "$$CHECK_CORE_PY"
	cd $(CORE_VENV) && bin/sqp-formation run obstacle --json run_obstacle.json

clean:
	rm -rf $(VENV) demo.png demo.json out

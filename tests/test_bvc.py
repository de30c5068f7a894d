"""The Buffered Voronoi Cell baseline."""

import cvxpy as cp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sims.metrics import run_metrics
from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation.bvc import BVCController, project_into_cell

coord = st.floats(-3, 3, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(coord, coord), min_size=1, max_size=6), coord, coord)
def test_projection_into_the_cell_is_the_exact_closest_point(points, gx, gy):
    # cells around the origin: half-planes n . p <= 1 with n from random directions
    normals = np.array([p for p in points if np.hypot(*p) > 0.1])
    if normals.size == 0:
        return
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    offsets = np.ones(len(normals))
    goal = np.array([gx, gy])
    x = cp.Variable(2)
    cp.Problem(cp.Minimize(cp.sum_squares(x - goal)), [normals @ x <= offsets]).solve()
    np.testing.assert_allclose(project_into_cell(goal, normals, offsets), x.value, atol=1e-5)


def test_bvc_swaps_without_intrusion_and_the_mpc_is_shorter_and_faster():
    scenario = load_scenario("swap4")
    bvc = run_metrics(
        simulate(scenario, controller_factory=BVCController), scenario.controller.mpc.input_weight
    )
    mpc = run_metrics(simulate(scenario), scenario.controller.mpc.input_weight)
    assert bvc["reached"] and bvc["collisions"] == 0 and bvc["safety_intrusions"] == 0
    # the thesis's finding (Table 5.5): MPC shorter and faster than BVC
    assert mpc["mean_path_length_m"] < bvc["mean_path_length_m"]
    assert mpc["travel_time_s"] < bvc["travel_time_s"]

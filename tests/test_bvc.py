"""The Buffered Voronoi Cell baseline."""

import cvxpy as cp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sims.metrics import run_metrics
from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation.bvc import BVCController, cell_corners, project_into_cell
from tests.golden_records import path, platform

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


angle = st.floats(-np.pi, np.pi, allow_nan=False)


# bit for bit where the golden records were made (the same LAPACK build), else by residual
_GOLDEN_PLATFORM = str(np.load(path("swap4"))["platform"]) == platform()


def _corners_by_lapack(normals, offsets):
    """The cell's corners through np.linalg.solve (LAPACK's dgesv), pair by pair."""
    i, j = np.triu_indices(normals.shape[0], 1)
    a = np.stack([normals[i], normals[j]], axis=1)
    ok = np.abs(a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]) > 1e-12
    if not ok.any():
        return np.zeros((0, 2))
    b = np.stack([offsets[i], offsets[j]], axis=1)[ok]
    return np.linalg.solve(a[ok], b[..., None])[..., 0]


@settings(max_examples=300, deadline=None)
@given(
    st.lists(angle, min_size=0, max_size=8),
    st.lists(st.floats(-5, 5, allow_nan=False), min_size=8, max_size=8),
    st.integers(0, 2),
)
def test_cell_corners_are_lapacks_solutions_bit_for_bit(angles, offsets, copies):
    """The closed-form 2 x 2 solve of ``cell_corners`` gives exactly what np.linalg.solve
    gives (so the safety layer and BVC fly the same steps as with it), also with parallel
    and opposite faces among them; on another platform than the golden records' each
    corner lies on its two faces."""
    angles = list(angles)
    if copies and angles:  # parallel (copies 1) or opposite (copies 2) faces
        angles.append(angles[0] + (np.pi if copies == 2 else 0.0))
    normals = np.stack([np.cos(angles), np.sin(angles)], axis=1).reshape(-1, 2)
    b = np.resize(np.array(offsets), len(angles))
    expected = _corners_by_lapack(normals, b) if len(angles) >= 2 else np.zeros((0, 2))
    got = cell_corners(normals, b)
    assert got.shape == expected.shape
    if _GOLDEN_PLATFORM:
        assert np.array_equal(got, expected)
    else:  # another LAPACK build may round (e.g. fuse) differently: each corner on its faces
        i, j = np.triu_indices(len(angles), 1)
        n_i, n_j = normals[i], normals[j]
        ok = np.abs(n_i[:, 0] * n_j[:, 1] - n_i[:, 1] * n_j[:, 0]) > 1e-12
        for corner, a, c in zip(got, i[ok], j[ok], strict=True):
            scale = 1.0 + np.abs(corner).max()
            assert abs(normals[a] @ corner - b[a]) <= 1e-9 * scale
            assert abs(normals[c] @ corner - b[c]) <= 1e-9 * scale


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

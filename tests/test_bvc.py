"""The Buffered Voronoi Cell baseline."""

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sims.metrics import run_metrics
from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation.bvc import (
    DIRECT_FACES,
    BVCController,
    cell_corners,
    project_into_cell,
    project_into_cells,
    project_into_large_cell,
)
from sqp_formation.config import ControllerConfig
from sqp_formation.obstacles import Obstacle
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


def _largest_excess(points, normals, offsets):
    """The largest face excess (m) of each of ``points`` (G, 2)."""
    return (points @ normals.T - offsets).max(axis=1)


@settings(max_examples=120, deadline=None)
@given(
    st.integers(25, 60),
    st.integers(0, 2**32 - 1),
    st.sampled_from(["inside", "outside", "unknown"]),
)
def test_a_large_cell_projects_as_through_every_face_and_corner(faces, seed, where):
    """``project_into_large_cell`` through the ring around a point of the cell (the given
    position where it is in the cell, else an LP's) gives the full projection's answers,
    in the cell, whether the position is in the cell, outside it, or not given."""
    rng = np.random.default_rng(seed)
    angles = rng.uniform(-np.pi, np.pi, faces)
    normals = np.column_stack([np.cos(angles), np.sin(angles)])
    if faces % 5 == 0:  # a repeated and an opposite face among them
        normals[1], normals[2] = normals[0], -normals[0]
    centre = rng.uniform(-1.0, 1.0, 2)
    depth = rng.choice([0.05, 0.3, 1.0])
    offsets = normals @ centre + rng.uniform(0.0, depth, faces)  # centre is in the cell
    position = centre.copy()
    if where == "outside":  # beyond face 0
        position += normals[0] * (offsets[0] - normals[0] @ centre + rng.uniform(0.01, 1.0))
        assert not np.all(normals @ position <= offsets)
    targets = position + rng.uniform(-1.0, 1.0, (9, 2))
    targets[0] = position  # the position itself is one target
    got = project_into_large_cell(
        targets, normals, offsets, None if where == "unknown" else position
    )
    full = project_into_cells(targets, normals, offsets)
    assert got.shape == targets.shape
    assert _largest_excess(got, normals, offsets).max() <= 1e-9
    np.testing.assert_allclose(
        np.hypot(*(got - targets).T), np.hypot(*(full - targets).T), rtol=0.0, atol=1e-9
    )
    np.testing.assert_allclose(got, full, rtol=0.0, atol=1e-6)  # the nearest point is unique


def test_an_empty_large_cell_sends_every_target_to_its_least_violating_point():
    """30 faces each 0.12 m beyond a centre in its own direction: no point is in all of
    them, and the centre, 0.12 m outside each, is the one point that violates them least.
    Every target gets it; BVC in such a cell (a robot inside every post's keep-out) stands
    still there."""
    centre = np.array([0.3, -0.2])
    angles = np.linspace(-np.pi, np.pi, 30, endpoint=False)
    normals = np.column_stack([np.cos(angles), np.sin(angles)])
    offsets = normals @ centre - 0.12
    targets = centre + np.random.default_rng(0).uniform(-2.0, 2.0, (7, 2))
    for inside in (None, targets[0]):
        got = project_into_large_cell(targets, normals, offsets, inside)
        np.testing.assert_allclose(got, np.tile(centre, (7, 1)), rtol=0.0, atol=1e-9)
        np.testing.assert_allclose(_largest_excess(got, normals, offsets), 0.12, atol=1e-9)
    ctl = BVCController(ControllerConfig(), (5.0, 0.0, 0.0))
    posts = [Obstacle((0.3 * np.cos(a), 0.3 * np.sin(a)), 0.02) for a in angles]
    normals, offsets = ctl.cell(np.zeros(3), posts)
    assert (
        normals.shape[0] > DIRECT_FACES and _largest_excess(np.zeros((1, 2)), normals, offsets) > 0
    )
    result = ctl.step(np.zeros(3), posts)
    assert np.all(np.isfinite(result.command))
    # the centre of the posts, where the robot is: it stays there
    np.testing.assert_allclose(result.plan_states[1, :2], 0.0, rtol=0.0, atol=1e-9)


def test_bvc_penned_in_by_many_posts_steps_in_bounded_memory():
    """300 posts around the robot: BVC's cell has 300 faces, whose every pair's corner
    checked against every face allocated hundreds of MB per projection (4 GB at 1000
    posts); through the ring it stays small. Each step ends in the cell, the right-hand
    rule runs, and the robot stays out of every post's keep-out."""
    import tracemalloc

    ctl = BVCController(ControllerConfig(), (5.0, 0.0, 0.0))
    angles = np.linspace(-np.pi, np.pi, 300, endpoint=False)
    posts = [Obstacle((0.43 * np.cos(a), 0.43 * np.sin(a)), 0.02) for a in angles]
    centres = np.array([post.position for post in posts])
    keep_out = 0.02 + ctl.config.robot.safety_radius
    q, stuck = np.zeros(3), 0
    tracemalloc.start()
    try:
        for _ in range(6):
            normals, offsets = ctl.cell(q, posts)
            result = ctl.step(q, posts)
            stuck = max(stuck, ctl._stuck)
            assert np.all(np.isfinite(result.command))
            assert np.all(result.command >= ctl.u_min) and np.all(result.command <= ctl.u_max)
            q = ctl.model.step(q, result.command)
            assert _largest_excess(q[None, :2], normals, offsets)[0] <= 1e-9
            assert np.hypot(*(centres - q[:2]).T).min() >= keep_out - 1e-9
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert stuck >= ctl.stuck_steps  # the right-hand rule ran
    assert peak < 100e6, f"peak {peak / 1e6:.0f} MB"


@pytest.mark.parametrize("beyond", [2.6e-14, 1e-6, 0.01])
def test_a_point_a_little_outside_a_large_cell_needs_no_lp(beyond, monkeypatch):
    """A robot a little outside its cell (a BVC robot on its face by rounding, or noise):
    the cell's point comes from its vertices near the robot, so no LP runs (and
    ``scipy.optimize`` is not needed in the loop), and the answers are the full
    projection's."""
    import scipy.optimize

    def no_lp(*args, **kwargs):
        raise AssertionError("the LP ran")

    monkeypatch.setattr(scipy.optimize, "linprog", no_lp)
    rng = np.random.default_rng(7)
    angles = rng.uniform(-np.pi, np.pi, 40)
    normals = np.column_stack([np.cos(angles), np.sin(angles)])
    offsets = rng.uniform(0.05, 0.3, 40)  # the origin is in the cell
    position = normals[0] * (offsets[0] + beyond)
    assert not np.all(normals @ position <= offsets)
    targets = position + rng.uniform(-0.1, 0.1, (6, 2))
    got = project_into_large_cell(targets, normals, offsets, position)
    full = project_into_cells(targets, normals, offsets)
    np.testing.assert_allclose(got, full, rtol=0.0, atol=1e-9)

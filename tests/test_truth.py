"""``sqp_formation.truth`` against hand computations on a known geometry.

The plan flies along the x axis, x_n = 0.125 n at steps n = 1..16 (binary fractions, so
most expected figures are exact); obstacles, robot rows, a map box and a formation band
are placed so that each class is violated by a known amount, and inactive or invalid
rows that would be violated more must not count. The merit is checked against the cost
plus each row's violation priced by hand (l1 v + l2 v^2, the l1 weight times a robot
row's price, ``HARD_WEIGHT`` for a hard class), summed with explicit loops.
"""

import math
from dataclasses import replace

import numpy as np
import pytest

from sqp_formation import truth
from sqp_formation.config import (
    ControllerConfig,
    FormationConfig,
    MPCConfig,
    Relaxation,
    RelaxationConfig,
)
from sqp_formation.problem import FormationTargets, RobotCircles
from sqp_formation.subproblem import HalfPlaneTerms

N = 16
SOFT = Relaxation("soft", l1_weight=30.0, l2_weight=20.0)


def _config(**relaxation) -> ControllerConfig:
    return ControllerConfig(
        mpc=MPCConfig(horizon=N, map_bounds=((-1.0, 1.5), (-1.0, 1.0))),
        relaxation=RelaxationConfig(
            **{c: relaxation.get(c, SOFT) for c in ("obstacle", "map", "robot", "formation")}
        ),
        formation=FormationConfig(band=0.125, max_neighbours=1),
    )


def _plan():
    """States (N+1, 3) along the x axis from the origin, heading 0; inputs (N, 3) at
    0.5 m/s (above the speed floor: no phi blending)."""
    X = np.zeros((N + 1, 3))
    X[:, 0] = 0.125 * np.arange(N + 1)
    U = np.tile([0.5, 0.0, 0.0], (N, 1))
    return X, U


def _geometry():
    """Obstacles, robot half-planes, robot circles and formation targets, each violated
    by a known amount (see the test)."""
    centres = np.zeros((2, N, 2))
    centres[0] = (1.0, 0.5)  # keep-out 0.25 + r_safety 0.4 = 0.65: 0.15 inside at x = 1
    centres[1] = (1.0, 5.0)  # far away
    radii = np.array([0.25, 0.25])
    normal = np.zeros((2, N, 2))
    normal[..., 1] = 1.0  # rows y >= offset
    offset = np.full((2, N), 0.25)  # 0.25 short wherever active
    offset[1] = 1.0  # 1.0 short, but never active
    active = np.zeros((2, N), bool)
    active[0, :4] = True
    price = np.full((2, N), 0.5)
    halfplanes = HalfPlaneTerms(normal, offset, active, price)
    circles_at = np.zeros((2, N, 2))
    circles_at[0] = (1.0, 0.375)  # radius 0.5: 0.125 short at x = 1
    circles_at[1, :, 0] = 0.125 * np.arange(1, N + 1)  # on top of me, but inactive
    circles = RobotCircles(circles_at, np.array([[True] * N, [False] * N]), 0.5)
    their = np.zeros((1, N, 3))
    their[0, :, 0] = 0.125 * np.arange(1, N + 1)
    their[0, :, 1] = 1.0  # 1 m beside me: |1 - 0.75| - band 0.125 = 0.125 over
    valid = np.ones((1, N), bool)
    valid[0, -4:] = False
    their[0, -4:, 1] = 9.0  # far off, but invalid
    formation = FormationTargets(np.array([0.75]), their, valid)
    return centres, radii, halfplanes, circles, formation


def test_violations_of_a_known_geometry():
    cfg = _config()
    X, _ = _plan()
    centres, radii, halfplanes, circles, formation = _geometry()
    out = truth.violations(cfg, X, centres, radii, halfplanes, formation)
    assert list(out) == ["obstacle", "map", "robot", "formation"]
    assert out["obstacle"] == pytest.approx(0.65 - 0.5, abs=1e-15)
    assert out["map"] == 0.5  # x_16 = 2.0, the box ends at 1.5
    assert out["robot"] == 0.25
    assert out["formation"] == 0.125
    assert truth.violations(cfg, X, robots=circles)["robot"] == 0.125
    # without a band, no formation entry; without map bounds, no map violation
    plain = replace(cfg, mpc=replace(cfg.mpc, map_bounds=None), formation=FormationConfig())
    assert truth.violations(plain, X, centres, radii, None, formation) == {
        "obstacle": pytest.approx(0.15, abs=1e-15),
        "map": 0.0,
        "robot": 0.0,
    }


def test_violations_are_zero_for_a_plan_that_keeps_out():
    cfg = _config()
    X, _ = _plan()
    X[:, 0] *= 0.5  # within the box
    centres = np.full((1, N, 2), 5.0)
    halfplanes = HalfPlaneTerms(
        np.tile([0.0, 1.0], (1, N, 1)), np.full((1, N), -0.1), np.ones((1, N), bool)
    )
    their = np.zeros((1, N, 3))
    their[0, :, 0], their[0, :, 1] = X[1:, 0], 0.8
    formation = FormationTargets(np.array([0.75]), their, np.ones((1, N), bool))
    out = truth.violations(cfg, X, centres, np.array([0.5]), halfplanes, formation)
    assert out == {"obstacle": 0.0, "map": 0.0, "robot": 0.0, "formation": 0.0}
    assert truth.violations(cfg, X) == {"obstacle": 0.0, "map": 0.0, "robot": 0.0}


def test_nonlinear_cost_by_hand():
    cfg = ControllerConfig(mpc=MPCConfig(model="single_integrator", horizon=N))
    X = np.tile([1.0, 0.0], (N + 1, 1))  # 1 m from the goal at every step
    U = np.tile([0.5, 0.0], (N, 1))
    q, qf = cfg.mpc.state_weight[0], cfg.mpc.terminal_weight[0]
    r, e = cfg.mpc.input_weight[0], cfg.mpc.effort_weight[0]
    expected = N * q + qf + N * r * 0.25 + e * 0.25  # Delta u_0 = 0.5 against rest
    assert truth.nonlinear_cost(cfg, (0.0, 0.0), X, U, np.zeros(2)) == expected
    their = np.tile([1.0, 1.0], (1, N, 1))  # 1 m beside, 0.75 wanted, at 4 valid steps
    valid = np.zeros((1, N), bool)
    valid[0, 2:6] = True
    formation = FormationTargets(np.array([0.75]), their, valid)
    with_formation = truth.nonlinear_cost(cfg, (0.0, 0.0), X, U, np.zeros(2), formation)
    assert with_formation == expected + 4 * cfg.formation.weight * 0.25**2


def _priced_by_hand(cfg, X, centres, radii, halfplanes, formation) -> float:
    """Sum over every row and step of l1 v + l2 v^2, v its violation, in loops."""
    rel, rs = cfg.relaxation, cfg.robot.safety_radius

    def l1(relaxation, price=1.0):
        return relaxation.l1_weight * price if relaxation.soft else truth.HARD_WEIGHT

    total = 0.0
    for n in range(N):
        x, y = X[n + 1, :2]
        for c, r in zip(centres, radii, strict=True):
            v = max(0.0, r + rs - math.hypot(x - c[n, 0], y - c[n, 1]))
            total += l1(rel.obstacle) * v + rel.obstacle.l2_weight * v * v
        for s in range(halfplanes.offset.shape[0]):
            if halfplanes.active[s, n]:
                a = halfplanes.normal[s, n]
                v = max(0.0, halfplanes.offset[s, n] - (a[0] * x + a[1] * y))
                total += l1(rel.robot, halfplanes.price[s, n]) * v + rel.robot.l2_weight * v * v
        for p, (lo, hi) in zip((x, y), cfg.mpc.map_bounds, strict=True):
            v = max(0.0, lo - p, p - hi)
            total += l1(rel.map) * v + rel.map.l2_weight * v * v
        for f in range(formation.states.shape[0]):
            if formation.valid[f, n]:
                d = math.hypot(x - formation.states[f, n, 0], y - formation.states[f, n, 1])
                v = max(0.0, abs(d - formation.desired[f]) - cfg.formation.band)
                total += l1(rel.formation) * v + rel.formation.l2_weight * v * v
    return total


@pytest.mark.parametrize("hard", [(), ("map",), ("obstacle", "formation")])
def test_merit_is_the_cost_plus_every_rows_priced_violation(hard):
    cfg = _config(**{c: Relaxation("hard") for c in hard})
    X, U = _plan()
    centres, radii, halfplanes, _, formation = _geometry()
    goal, last = np.array([3.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0])
    cost = truth.nonlinear_cost(cfg, goal, X, U, last, formation)
    priced = _priced_by_hand(cfg, X, centres, radii, halfplanes, formation)
    assert priced > (truth.HARD_WEIGHT if hard else 10.0)  # every class is violated
    merit = truth.merit(cfg, goal, X, U, last, centres, radii, halfplanes, formation)
    assert merit == pytest.approx(cost + priced, rel=1e-13)


def test_merit_of_a_feasible_plan_is_its_cost_and_blends_phi_at_rest():
    cfg = replace(_config(), mpc=replace(_config().mpc, map_bounds=None))
    cfg = replace(cfg, formation=FormationConfig())
    X, U = _plan()
    U[3] = [0.0, 2.5, 0.0]  # at rest, pointing anywhere: phi is held there
    goal, last = np.array([3.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0])
    none = np.zeros((0, N, 2)), np.zeros(0)
    merit = truth.merit(cfg, goal, X, U, last, *none, None, None)
    floor = cfg.mpc.speed_floor
    assert merit == truth.nonlinear_cost(cfg, goal, X, U, last, rest_speed=floor)
    held = U.copy()
    held[3, 1] = 0.0  # the previous stage's phi
    assert merit == pytest.approx(truth.nonlinear_cost(cfg, goal, X, held, last), rel=1e-14)


def test_slack_weight_prices_soft_rows_and_hard_ones():
    assert truth.slack_weight(SOFT) == 30.0
    np.testing.assert_array_equal(truth.slack_weight(SOFT, np.array([1.0, 0.5])), [30.0, 15.0])
    assert truth.slack_weight(Relaxation("hard")) == truth.HARD_WEIGHT
    assert truth.slack_weight(Relaxation("hard"), np.array([0.5])) == truth.HARD_WEIGHT

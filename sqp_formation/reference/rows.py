"""The inequality rows g(z) >= 0 of the reference's NLP: which, and with which slack.

Rows the robot cannot reach within the horizon (an obstacle, neighbour, half-plane or map
edge farther from q_0 than n dt v_max at step n) are implied by the dynamics and the speed
bound and are left out: SLSQP's dense subproblems stay small, the problem is the same.
Each soft class's rows get slacks priced by ``truth.slack_weight``, the price the QP and
the merit use.
"""

from dataclasses import dataclass

import numpy as np

from sqp_formation.config import ControllerConfig, Relaxation
from sqp_formation.problem import RobotCircles
from sqp_formation.subproblem import HalfPlaneTerms
from sqp_formation.truth import slack_weight

from .step_problem import StepProblem

REACH_MARGIN = 1e-6
"""m: a row is dropped only when it is this far out of reach."""


@dataclass(frozen=True)
class ConstraintRows:
    """Inequality rows g_i(z) >= 0 on the positions p_1..p_N, plus slacks.

    Circle rows: g = sign * ||p_stage - centre|| + const (+ s). Linear rows:
    g = normal . p_stage + const (+ s). A row's slack is its index among the slacks, -1
    for a hard row; a slack may serve several rows (the map's lower and upper row, the
    band's two sides).

    Attributes
    ----------
    c_stage : (C,) int, circle rows' step index (0 for predicted step 1)
    c_centre : (C, 2) their centres (m)
    c_sign : (C,) +1 (keep out) or -1 (keep within)
    c_const : (C,) their constants (m)
    c_slack : (C,) int, their slack, -1 when hard
    l_stage : (L,) int, linear rows' step index
    l_normal : (L, 2) their normals
    l_const : (L,) their constants (m)
    l_slack : (L,) int, their slack, -1 when hard
    l1 : (n_slack,) l1 weight of each slack (per m)
    l2 : (n_slack,) l2 weight of each slack (per m^2)
    """

    c_stage: np.ndarray
    c_centre: np.ndarray
    c_sign: np.ndarray
    c_const: np.ndarray
    c_slack: np.ndarray
    l_stage: np.ndarray
    l_normal: np.ndarray
    l_const: np.ndarray
    l_slack: np.ndarray
    l1: np.ndarray
    l2: np.ndarray

    @property
    def count(self) -> int:
        """Number of rows, circles first."""
        return self.c_stage.size + self.l_stage.size

    @property
    def slacks(self) -> int:
        """Number of slack variables."""
        return self.l1.size


def reach(config: ControllerConfig, nu: int) -> tuple[np.ndarray, np.ndarray]:
    """How far (m) the robot can be from q_0 at steps 1..N, from the speed bound.

    Parameters
    ----------
    config : the configuration (dt, v_max, horizon N)
    nu : input dimension: 3 for the polar model (||v|| <= v_max), 2 for the single
        integrator (the box |u_x|, |u_y| <= v_max)

    Returns
    -------
    (along any direction (N,), along one axis (N,)), each with ``REACH_MARGIN`` added.
    """
    mpc = config.mpc
    axis = mpc.dt * mpc.v_max * np.arange(1, mpc.horizon + 1) + REACH_MARGIN
    return (axis if nu == 3 else np.sqrt(2.0) * axis), axis


class _Slacks:
    """Hands out slack indices, priced by ``truth.slack_weight``."""

    def __init__(self):
        self.used = 0
        self.l1: list[np.ndarray] = []
        self.l2: list[np.ndarray] = []

    def take(self, count: int, relaxation: Relaxation, price=None) -> np.ndarray:
        """Slack indices for ``count`` rows (-1 each for a hard class)."""
        if not relaxation.soft:
            return np.full(count, -1)
        idx = np.arange(self.used, self.used + count)
        self.used += count
        self.l1.append(np.broadcast_to(slack_weight(relaxation, price), (count,)))
        self.l2.append(np.full(count, relaxation.l2_weight))
        return idx


def build_rows(
    config: ControllerConfig,
    problem: StepProblem,
    state: np.ndarray,
    nu: int,
    hard_map_rows: bool = False,
) -> ConstraintRows:
    """The inequality rows of ``problem`` that the robot can reach from ``state``.

    Parameters
    ----------
    config : the configuration (r_safety, relaxation, map bounds, formation band)
    problem : the step's obstacles, robot constraints and formation targets
    state : (nx,) measured state q_0
    nu : input dimension (3 polar, 2 single integrator)
    hard_map_rows : a hard map box becomes rows (single shooting); without it, multiple
        shooting bounds the state variables instead

    Returns
    -------
    The rows, each class hard or with a slack per row as ``config.relaxation`` says.
    """
    N = config.mpc.horizon
    reach_any, reach_axis = reach(config, nu)
    p0 = state[:2]
    rel = config.relaxation
    rs = config.robot.safety_radius
    circ: list[tuple] = []
    lin: list[tuple] = []
    slacks = _Slacks()

    def reachable_circles(centres, radius):  # (S, N, 2), (S, N) -> (S, N) bool
        gap = np.hypot(centres[..., 0] - p0[0], centres[..., 1] - p0[1])
        return gap - reach_any < radius

    S = problem.radii.size
    if S:  # obstacles, eq. 4.11a
        r = np.broadcast_to((problem.radii + rs)[:, None], (S, N))
        s, n = np.nonzero(reachable_circles(problem.centres, r))
        circ.append(
            (n, problem.centres[s, n], np.ones(n.size), -r[s, n], slacks.take(n.size, rel.obstacle))
        )
    robots = problem.robots
    if isinstance(robots, HalfPlaneTerms) and robots.active.any():
        nrm = robots.normal
        size = np.hypot(nrm[..., 0], nrm[..., 1]) if nu == 3 else np.abs(nrm).sum(axis=-1)
        lowest = nrm[..., 0] * p0[0] + nrm[..., 1] * p0[1] - size * reach_axis
        s, n = np.nonzero(robots.active & (lowest < robots.offset))
        price = None if robots.price is None else robots.price[s, n]
        lin.append((n, nrm[s, n], -robots.offset[s, n], slacks.take(n.size, rel.robot, price)))
    elif isinstance(robots, RobotCircles) and robots.active.any():
        s, n = np.nonzero(robots.active & reachable_circles(robots.centres, robots.radius))
        radius = np.full(n.size, -robots.radius)
        circ.append(
            (n, robots.centres[s, n], np.ones(n.size), radius, slacks.take(n.size, rel.robot))
        )
    if config.mpc.map_bounds is not None and (rel.map.soft or hard_map_rows):
        eye = np.eye(2)
        for axis, (lo, hi) in enumerate(config.mpc.map_bounds):
            low = p0[axis] - reach_axis < lo
            high = p0[axis] + reach_axis > hi
            need = np.flatnonzero(low | high)
            sl = np.full(N, -1)
            sl[need] = slacks.take(need.size, rel.map)  # one slack for both rows, as the QP
            for keep, sign, const in ((low, 1.0, -lo), (high, -1.0, hi)):
                n = np.flatnonzero(keep)
                normal = np.broadcast_to(sign * eye[axis], (n.size, 2))
                lin.append((n, normal, np.full(n.size, const), sl[n]))  # sign (p - bound) >= 0
    band = config.formation.band
    form = problem.formation
    if band is not None and form is not None:
        f, n = np.nonzero(np.asarray(form.valid, bool) & (config.formation.weight > 0))
        if f.size:
            sl = slacks.take(n.size, rel.formation)
            centre = np.asarray(form.states)[f, n, :2]
            d = np.asarray(form.desired, dtype=float)[f]
            circ.append((n, centre, -np.ones(f.size), band + d, sl))  # d - d_ij <= band
            circ.append((n, centre, np.ones(f.size), band - d, sl))  # d - d_ij >= -band

    def cat(groups, i, shape):
        return np.concatenate([g[i] for g in groups]) if groups else np.zeros(shape)

    return ConstraintRows(
        c_stage=cat(circ, 0, 0).astype(int),
        c_centre=cat(circ, 1, (0, 2)),
        c_sign=cat(circ, 2, 0),
        c_const=cat(circ, 3, 0),
        c_slack=cat(circ, 4, 0).astype(int),
        l_stage=cat(lin, 0, 0).astype(int),
        l_normal=cat(lin, 1, (0, 2)),
        l_const=cat(lin, 2, 0),
        l_slack=cat(lin, 3, 0).astype(int),
        l1=np.concatenate(slacks.l1) if slacks.l1 else np.zeros(0),
        l2=np.concatenate(slacks.l2) if slacks.l2 else np.zeros(0),
    )


__all__ = ["REACH_MARGIN", "ConstraintRows", "build_rows", "reach"]

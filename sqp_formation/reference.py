"""Nonlinear reference controller: the per-robot MPC solved as the original non-convex NLP.

``SQPController`` convexifies one robot's optimal control problem (thesis eq. 4.10 with the
costs 4.6, 4.9 and 4.14) and solves a QP per step. ``ReferenceController`` solves the *same*
problem without convexification, with ``scipy.optimize.minimize(method="SLSQP")`` and
analytic derivatives, so that the convex controller can be compared with the problem it
approximates: at a fixed point of the convexification (``SQPConfig(mode="converged")``) the
two must agree, and the true cost and the true constraint violations of either plan can be
evaluated with the pure functions ``nonlinear_cost`` and ``constraint_violation``. It has
the interface of ``SQPController`` (constructor, ``step``, ``set_goal``, ``reset``,
``set_formation``, ``plan``), so ``sims.simulator.simulate(...,
controller_factory=ReferenceController)`` runs it in closed loop. No CasADi is needed.

The problem at control step k (polar model; the single integrator is the same with
q = (x, y), u = (u_x, u_y) and no angles)
-----------------------------------------------------------------------------------------
Variables: the predicted states q_1..q_N (q_0 is the measured state and is eliminated,
eq. 4.8a), the thesis's inputs u_n = (v_n, phi_n, omega_n), n = 0..N-1 (eq. 4.3), and one
slack s >= 0 per soft constraint row.

Dynamics (eq. 4.5, 4.8b), equality constraints: q_{n+1} = f(q_n, u_n), with f
``PolarKinematics.step`` exactly. With ``transcription="single_shooting"`` the states are
eliminated instead (rolled out from q_0 by eq. 4.5 in closed form), which leaves the
inputs and slacks as the only variables and no equality constraints: the same problem,
and SLSQP's dense subproblems are smaller (about 2.5 times faster in closed loop at
N = 20).

Input bounds (eq. 4.8d): 0 <= v_n <= v_max (the speed bound is exact, where the QP uses an
inscribed polygon), |omega_n| <= omega_max, phi_n free (a quadrotor flies in any
direction; the convex controller allows any direction too). Single integrator: the box
|u_x|, |u_y| <= v_max, as in the QP.

Cost, term by term the cost the convex controller's QP has at its fixed point:

- navigation (eq. 4.6): sum_{n=0}^{N-1} (q_n - g)' Q (q_n - g) + (q_N - g)' Q_f (q_N - g),
  the heading error wrapped to (-pi, pi], plus sum_{n=0}^{N-1} u_n' R u_n with
  R = diag(input_weight) on (v, phi, omega), phi wrapped;
- effort (eq. 4.9, extended to n = 0 as the controller does): sum_{n=0}^{N-1}
  (u_n - u_{n-1})' R_eff (u_n - u_{n-1}), u_{-1} the last applied command, the phi
  difference wrapped; the Delta phi_0 term is dropped when the last applied speed is below
  ``MPCConfig.speed_floor`` (phi is undefined at rest), as in the controller;
- formation (eq. 4.14), with neighbours from ``set_formation`` whose messages arrived:
  sum_j sum_{n=1}^{N} [S0 (||p_n - p_j(n)|| - d_ij)^2 + S1 wrap(theta_n - theta_j(n))^2]
  over the steps where the neighbour's aligned plan is valid (aligned exactly as the
  convex controller does, ``align_many`` with ``AvoidanceConfig.interpolate``). The
  controller's proximal damping term vanishes at its fixed point and is not part of the
  problem;
- slacks: l1_weight s + l2_weight s^2 per soft row (``RelaxationConfig``), the same exact
  penalty as the QP's.

Inequality constraints, for the predicted positions p_1..p_N, each class hard or soft
(with its own slack, g(z) + s >= 0) as ``config.relaxation`` says:

- obstacles (eq. 4.11a): ||p_n - c_n|| >= r_obstacle + r_safety, the centre c_n predicted
  at constant velocity (``predict_centres``), for the nearest ``max_obstacles`` obstacles
  (the ones the QP gives a slot);
- map (eq. 4.8c): the box ``MPCConfig.map_bounds`` (hard: variable bounds; soft: one slack
  per position coordinate and step, shared by the lower and the upper row, as in the QP);
- robots, by ``AvoidanceConfig.mode``: ``"buffered"``: the half-planes of
  ``sqp_formation.neighbours.robot_halfplanes`` with the arguments the convex controller
  passes (they are linear already, so both controllers face identical robot
  constraints); ``"one_sided"``: the true circles ||p_n - p_j(n)|| >= 2 r_safety for the
  valid aligned samples (eq. 4.13; eq. 4.12 with position sharing), the same neighbour
  per step as the QP's slots; ``"priority"``: those circles for lower ids only; ``"off"``:
  none;
- formation band (``FormationConfig.band``, optional): | ||p_n - p_j(n)|| - d_ij | <= band.

Solving
-------
Every function is vectorised over the horizon, with dense analytic gradients and
Jacobians. SLSQP's quasi-Newton Hessian needs of the order of the number of variables in
iterations, each dense and cubic in it: at N = 20 a step takes 0.05-0.5 s, at N = 40 some
300-450 iterations (raise ``maxiter``) and 5-20 s; beyond that it is an offline tool.
Rows the robot cannot reach within the horizon (an obstacle, neighbour, half-plane or map
edge farther from q_0 than n dt v_max at step n) are implied by the dynamics and the speed
bound and are left out, which keeps SLSQP's dense subproblems small without changing the
problem.

The initial guess is the previous solution shifted one step and started at the measured
state (the convex controller's linearisation point); on the first step the robot holds
still at the measured state. At v = 0 the model loses its phi column (eq. 4.5 is
singular at rest), and holding still with a direction that does not descend (e.g. at
right angles to the goal) is a KKT point SLSQP would stop at; so where the initial guess's
speed is below ``speed_floor`` and its direction is more than 60 degrees off the steepest
descent of the cost-to-go, its phi is turned onto that descent (the direction the convex
controller's QP, linear in the world velocity, is free to choose).

SLSQP runs with ``maxiter`` (300) and ``ftol`` (1e-9); SLSQP's ``ftol`` is absolute, so
the objective is divided by max(1, its value at the initial guess), which makes ``ftol``
relative. Its exit mode maps to a ``SolveStatus``: 0 -> SOLVED, 9 -> MAX_ITER, 4
("inequality constraints incompatible") -> PRIMAL_INFEASIBLE, 8 ("positive directional
derivative for linesearch": SLSQP's line search stalled) -> SOLVED_INACCURATE if the point
passes the residual check (SLSQP stalled at its accuracy limit, typically at the optimum
when the plan ends at rest; NUMERICAL_ERROR instead when ``accept_stalled`` is False),
PRIMAL_INFEASIBLE if it does not (stalled at a local infeasibility), anything else
(e.g. 3, "more than 3n iterations in LSQ subproblem") or a non-finite result ->
NUMERICAL_ERROR. A solution whose largest violation of the NLP's constraints (dynamics,
rows with their slacks, bounds) exceeds ``SolverConfig.residual_tolerance`` is
RESIDUAL_CHECK_FAILED. As in the convex controller, a failure with a previous plan is
retried once from holding still (``StepResult.recovered``); if that fails too, the
fallback is the controller's: the previous plan shifted one step with a braking tail,
re-predicted from the measured state in the world-velocity inputs, or braking when none is
left. The solve runs with scipy's bundled OpenBLAS limited to one thread
(``blas_threads``): on a small machine the threads otherwise slow SLSQP 10-20 fold.
``solver="ipopt"`` uses ``cyipopt.minimize_ipopt`` instead of SLSQP when cyipopt is
installed (optional, not a dependency; its return codes map alike).
"""

import ctypes
import glob
import os
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache

import numpy as np
import scipy
from scipy.optimize import minimize

from linearize import WorldVelocityKinematics, to_polar, to_world_velocity
from linearize.angles import wrap_angle
from sqp_formation.config import ControllerConfig
from sqp_formation.controller_base import ControllerBase
from sqp_formation.errors import ConfigError
from sqp_formation.messages import PlanMessage, make_message
from sqp_formation.model import input_bounds, make_model
from sqp_formation.neighbours import NeighbourPlans, robot_halfplanes
from sqp_formation.obstacles import Obstacle, obstacle_arrays, predict_centres
from sqp_formation.problem import FormationTargets, RobotCircles, formation_targets
from sqp_formation.results import StepResult
from sqp_formation.status import SolveStatus
from sqp_formation.subproblem import HalfPlaneTerms
from sqp_formation.truth import _Cost, _cost_terms, _make_cost, nonlinear_cost, violations

SOLVERS = ("slsqp", "ipopt")
TRANSCRIPTIONS = ("multiple_shooting", "single_shooting")
_REACH_MARGIN = 1e-6  # m: a row is dropped only when it is that far out of reach

_SLSQP_STATUS = {
    0: SolveStatus.SOLVED,
    4: SolveStatus.PRIMAL_INFEASIBLE,  # inequality constraints incompatible
    9: SolveStatus.MAX_ITER,
}
_STALLED = object()  # SLSQP's exit mode 8, decided by the residual check
_IPOPT_STATUS = {
    0: SolveStatus.SOLVED,
    1: SolveStatus.SOLVED_INACCURATE,  # solved to acceptable level
    2: SolveStatus.PRIMAL_INFEASIBLE,  # converged to a point of local infeasibility
    -1: SolveStatus.MAX_ITER,
    -4: SolveStatus.TIME_LIMIT,
    -5: SolveStatus.TIME_LIMIT,
}


# -- BLAS threads -----------------------------------------------------------------------------
@cache
def _openblas_threads():
    """(get, set) of the thread count of scipy's bundled OpenBLAS, or None if not found.

    SLSQP's dense linear algebra on matrices of a few hundred rows is 10-20 times slower
    with a multi-threaded OpenBLAS on a small machine (the threads contend, worse after
    other libraries started theirs), so the solve runs with one thread.
    """
    folder = os.path.join(os.path.dirname(scipy.__file__), os.pardir, "scipy.libs")
    for path in sorted(glob.glob(os.path.join(folder, "libscipy_openblas*.so*"))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for suffix in ("", "64_"):
            get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}", None)
            put = getattr(lib, f"scipy_openblas_set_num_threads{suffix}", None)
            if get is not None and put is not None:
                get.restype, put.argtypes = ctypes.c_int, [ctypes.c_int]
                return get, put
    return None


@contextmanager
def _blas_threads(count: int | None):
    """Limit scipy's OpenBLAS to ``count`` threads inside the block (no-op for None)."""
    funcs = _openblas_threads() if count is not None else None
    if funcs is None:
        yield
        return
    get, put = funcs
    before = get()
    put(count)
    try:
        yield
    finally:
        put(before)


# -- problem data ------------------------------------------------------------------------
@dataclass(frozen=True)
class StepProblem:
    """What constrains and shapes one step's plan, beyond the model and the goal.

    Attributes
    ----------
    centres : (S, N, 2) predicted centres of the obstacles given a slot, k+1..k+N (m)
    radii : (S,) their radii r_obstacle (m), without r_safety
    robots : robot constraints: ``HalfPlaneTerms`` (buffered mode), ``RobotCircles``
        (one-sided, priority) or None (off, or no neighbour)
    formation : ``FormationTargets`` or None
    neighbours : the neighbours within the communication radius
    """

    centres: np.ndarray
    radii: np.ndarray
    robots: HalfPlaneTerms | RobotCircles | None
    formation: FormationTargets | None
    neighbours: NeighbourPlans


def robot_constraints(
    config: ControllerConfig,
    robot_id: int,
    neighbours: NeighbourPlans,
    linearisation_positions: np.ndarray,
) -> HalfPlaneTerms | RobotCircles | None:
    """The robot constraints of the true problem for the avoidance mode.

    Parameters
    ----------
    neighbours : from ``gather_neighbours``
    linearisation_positions : (N, 2) the initial guess's positions at k+1..k+N (m): the
        convex controller's linearisation point. Used by the half-planes wherever the
        controller uses it, and, as there, to choose which neighbours fill the ``slots``
        at each step when there are more of them

    Returns
    -------
    buffered: ``robot_halfplanes`` exactly as ``SQPController.linearise`` calls it;
    one_sided / priority: ``RobotCircles`` (2 r_safety around each valid sample given a
    slot; priority: lower ids only); off or no neighbour: None.
    """
    avoid = config.avoidance
    slots = avoid.slots
    if slots == 0 or neighbours.count == 0:
        return None
    keep_out = config.robot.safety_radius
    if avoid.mode == "buffered":
        return robot_halfplanes(
            avoid, robot_id, neighbours, linearisation_positions, keep_out, slots
        )
    mask = neighbours.valid.copy()
    if avoid.mode == "priority":
        mask &= (neighbours.ids < robot_id)[:, None]
    centres = neighbours.positions
    if neighbours.count > slots:
        diff = linearisation_positions[None] - centres
        gap = np.where(mask, np.hypot(diff[..., 0], diff[..., 1]), np.inf)
        order = np.argsort(gap, axis=0, kind="stable")[:slots]  # (slots, N)
        centres = np.take_along_axis(centres, order[..., None], axis=0)
        mask = np.take_along_axis(mask, order, axis=0)
    return RobotCircles(centres, mask, 2.0 * keep_out)


# -- the true constraints ------------------------------------------------------------------
def constraint_violation(
    config: ControllerConfig,
    states: np.ndarray,
    centres: np.ndarray | None = None,
    radii: np.ndarray | None = None,
    robots: HalfPlaneTerms | RobotCircles | None = None,
    formation: FormationTargets | tuple | None = None,
) -> dict[str, float]:
    """Largest violation (m) of each true constraint class by a plan: ``truth.violations``
    (the optional arguments default to none)."""
    return violations(config, states, centres, radii, robots, formation)


@dataclass(frozen=True)
class _Rows:
    """Inequality rows g_i(z) >= 0 on the positions p_1..p_N, plus slacks.

    Circle rows: g = sign * ||p_stage - centre|| + const (+ s). Linear rows:
    g = a . p_stage + const (+ s). ``slack`` is the slack variable's index among the
    slacks, -1 for a hard row; a slack may serve several rows.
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
    l1: np.ndarray  # (n_slack,) weights of each slack
    l2: np.ndarray

    @property
    def count(self) -> int:
        return self.c_stage.size + self.l_stage.size

    @property
    def slacks(self) -> int:
        return self.l1.size


def _reach(config: ControllerConfig, nu: int) -> tuple[np.ndarray, np.ndarray]:
    """How far (m) the robot can be from q_0 at steps 1..N: along any direction (N,) and
    along one axis (N,), from the speed bound (polar: ||v|| <= v_max; single integrator:
    the box). Rows that cannot be reached are implied by the dynamics and are dropped."""
    mpc = config.mpc
    axis = mpc.dt * mpc.v_max * np.arange(1, mpc.horizon + 1) + _REACH_MARGIN
    return (axis if nu == 3 else np.sqrt(2.0) * axis), axis


def _build_rows(
    config: ControllerConfig,
    problem: StepProblem,
    state: np.ndarray,
    nu: int,
    hard_map_rows: bool = False,
) -> _Rows:
    """The inequality rows of ``problem`` that the robot can reach from ``state`` (nx,),
    hard or with a slack per ``config.relaxation``. A hard map box becomes rows only with
    ``hard_map_rows`` (single shooting; multiple shooting bounds the state variables)."""
    N = config.mpc.horizon
    reach, reach_axis = _reach(config, nu)
    p0 = state[:2]
    rel = config.relaxation
    rs = config.robot.safety_radius
    circ: list[tuple] = []
    lin: list[tuple] = []
    l1: list[np.ndarray] = []
    l2: list[np.ndarray] = []
    used = 0

    def slack(stages: np.ndarray, relaxation, price: np.ndarray | None = None) -> np.ndarray:
        """Slack indices for rows at ``stages`` (0 for predicted step 1), priced as the QP
        prices them (``l1_weight``, times the rows' ``price``)."""
        nonlocal used
        count = stages.size
        if not relaxation.soft:
            return np.full(count, -1)
        idx = np.arange(used, used + count)
        used += count
        weight = np.full(count, relaxation.l1_weight)
        l1.append(weight if price is None else weight * price)
        l2.append(np.full(count, relaxation.l2_weight))
        return idx

    def reachable_circles(centres, radius):  # (S, N, 2), (S, N) -> (S, N) bool
        gap = np.hypot(centres[..., 0] - p0[0], centres[..., 1] - p0[1])
        return gap - reach < radius

    S = problem.radii.size
    if S:  # obstacles, eq. 4.11a
        r = np.broadcast_to((problem.radii + rs)[:, None], (S, N))
        s, n = np.nonzero(reachable_circles(problem.centres, r))
        circ.append((n, problem.centres[s, n], np.ones(n.size), -r[s, n], slack(n, rel.obstacle)))
    robots = problem.robots
    if isinstance(robots, HalfPlaneTerms) and robots.active.any():
        nrm = robots.normal
        size = np.hypot(nrm[..., 0], nrm[..., 1]) if nu == 3 else np.abs(nrm).sum(axis=-1)
        lowest = nrm[..., 0] * p0[0] + nrm[..., 1] * p0[1] - size * reach_axis
        s, n = np.nonzero(robots.active & (lowest < robots.offset))
        price = None if robots.price is None else robots.price[s, n]
        lin.append((n, nrm[s, n], -robots.offset[s, n], slack(n, rel.robot, price)))
    elif isinstance(robots, RobotCircles) and robots.active.any():
        s, n = np.nonzero(robots.active & reachable_circles(robots.centres, robots.radius))
        circ.append(
            (
                n,
                robots.centres[s, n],
                np.ones(n.size),
                np.full(n.size, -robots.radius),
                slack(n, rel.robot),
            )
        )
    if config.mpc.map_bounds is not None and (rel.map.soft or hard_map_rows):
        eye = np.eye(2)
        for axis, (lo, hi) in enumerate(config.mpc.map_bounds):
            low = p0[axis] - reach_axis < lo
            high = p0[axis] + reach_axis > hi
            need = np.flatnonzero(low | high)
            sl = np.full(N, -1)
            sl[need] = slack(need, rel.map)  # one slack for both rows, as the QP
            for keep, sign, const in ((low, 1.0, -lo), (high, -1.0, hi)):
                n = np.flatnonzero(keep)
                normal = np.broadcast_to(sign * eye[axis], (n.size, 2))
                lin.append((n, normal, np.full(n.size, const), sl[n]))  # sign (p - bound) >= 0
    band = config.formation.band
    form = problem.formation
    if band is not None and form is not None:
        f, n = np.nonzero(np.asarray(form.valid, bool) & (config.formation.weight > 0))
        if f.size:
            sl = slack(n, rel.formation)
            centre = np.asarray(form.states)[f, n, :2]
            d = np.asarray(form.desired, dtype=float)[f]
            circ.append((n, centre, -np.ones(f.size), band + d, sl))  # d - d_ij <= band
            circ.append((n, centre, np.ones(f.size), band - d, sl))  # d - d_ij >= -band

    def cat(groups, i, shape):
        return np.concatenate([g[i] for g in groups]) if groups else np.zeros(shape)

    return _Rows(
        c_stage=cat(circ, 0, 0).astype(int),
        c_centre=cat(circ, 1, (0, 2)),
        c_sign=cat(circ, 2, 0),
        c_const=cat(circ, 3, 0),
        c_slack=cat(circ, 4, 0).astype(int),
        l_stage=cat(lin, 0, 0).astype(int),
        l_normal=cat(lin, 1, (0, 2)),
        l_const=cat(lin, 2, 0),
        l_slack=cat(lin, 3, 0).astype(int),
        l1=np.concatenate(l1) if l1 else np.zeros(0),
        l2=np.concatenate(l2) if l2 else np.zeros(0),
    )


class _NLP:
    """One step's NLP in the decision vector z = [q_1..q_N, u_0..u_{N-1}, slacks].

    Dense evaluation functions for SLSQP: objective, gradient, equality (dynamics) and
    inequality rows with their Jacobians, all vectorised over the horizon.
    """

    def __init__(
        self, config: ControllerConfig, model, state: np.ndarray, cost: _Cost, rows: _Rows
    ):
        mpc = config.mpc
        self.model, self.state, self.cost, self.rows = model, state, cost, rows
        self.N = N = mpc.horizon
        self.nx, self.nu = nx, nu = model.nx, model.nu
        self.nX, self.nU = N * nx, N * nu
        self.n = self.nX + self.nU + rows.slacks
        self.m = rows.count
        # bounds
        lo, hi = np.full(self.n, -np.inf), np.full(self.n, np.inf)
        u_lo, u_hi = input_bounds(config, nu)
        if nu == 3:
            u_lo[1], u_hi[1] = -np.inf, np.inf  # phi is free
        lo[self.nX : self.nX + self.nU] = np.tile(u_lo, N)
        hi[self.nX : self.nX + self.nU] = np.tile(u_hi, N)
        lo[self.nX + self.nU :] = 0.0
        if mpc.map_bounds is not None and not config.relaxation.map.soft:
            Xlo, Xhi = lo[: self.nX].reshape(N, nx), hi[: self.nX].reshape(N, nx)
            _, reach_axis = _reach(config, nu)
            for axis, (b_lo, b_hi) in enumerate(mpc.map_bounds):  # bounds in reach only
                Xlo[:, axis] = np.where(state[axis] - reach_axis < b_lo, b_lo, -np.inf)
                Xhi[:, axis] = np.where(state[axis] + reach_axis > b_hi, b_hi, np.inf)
        self.lower, self.upper = lo, hi
        # dynamics Jacobian: identity on q_{n+1}, -A_n on q_n (n >= 1), -B_n on u_n
        self._eq_template = np.zeros((self.nX, self.n))
        self._eq_template[np.arange(self.nX), np.arange(self.nX)] = 1.0
        r = np.arange(self.nX).reshape(N, nx)
        self._rA = r[1:, :, None]
        self._cA = r[:-1, None, :]
        self._rB = r[:, :, None]
        self._cB = (self.nX + np.arange(self.nU).reshape(N, nu))[:, None, :]
        # inequality Jacobian: constant parts once
        self._in_template = np.zeros((self.m, self.n))
        nc = rows.c_stage.size
        self._c_rows = np.arange(nc)
        self._c_cols = rows.c_stage[:, None] * nx + np.arange(2)
        l_rows = nc + np.arange(rows.l_stage.size)
        self._in_template[l_rows[:, None], rows.l_stage[:, None] * nx + np.arange(2)] = (
            rows.l_normal
        )
        slack_of_row = np.concatenate([rows.c_slack, rows.l_slack])
        soft = np.flatnonzero(slack_of_row >= 0)
        self._slack_of_row = slack_of_row
        self._in_template[soft, self.nX + self.nU + slack_of_row[soft]] = 1.0

    # -- packing -----------------------------------------------------------------------
    def unpack(self, z: np.ndarray):
        X = np.vstack([self.state[None], z[: self.nX].reshape(self.N, self.nx)])
        U = z[self.nX : self.nX + self.nU].reshape(self.N, self.nu)
        return X, U, z[self.nX + self.nU :]

    def pack(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """z from states (N+1, nx) and inputs (N, nu); slacks the least that are feasible."""
        z = np.zeros(self.n)
        z[: self.nX] = X[1:].ravel()
        z[self.nX : self.nX + self.nU] = U.ravel()
        z = np.clip(z, self.lower, self.upper)
        if self.rows.slacks:
            short = -self._rows_without_slack(z)
            s = np.zeros(self.rows.slacks)
            soft = self._slack_of_row >= 0
            np.maximum.at(s, self._slack_of_row[soft], short[soft])
            z[self.nX + self.nU :] = s
        return z

    # -- objective -----------------------------------------------------------------------
    def objective(self, z: np.ndarray) -> float:
        X, U, s = self.unpack(z)
        value = _cost_terms(self.cost, X, U, gradient=False)[0]
        return value + float(self.rows.l1 @ s + self.rows.l2 @ (s * s))

    def gradient(self, z: np.ndarray) -> np.ndarray:
        X, U, s = self.unpack(z)
        _, dX, dU = _cost_terms(self.cost, X, U)
        g = np.empty(self.n)
        g[: self.nX] = dX[1:].ravel()
        g[self.nX : self.nX + self.nU] = dU.ravel()
        g[self.nX + self.nU :] = self.rows.l1 + 2.0 * self.rows.l2 * s
        return g

    # -- dynamics (eq. 4.5) ------------------------------------------------------------
    def dynamics(self, z: np.ndarray) -> np.ndarray:
        X, U, _ = self.unpack(z)
        return (X[1:] - self.model.step(X[:-1], U)).ravel()

    def dynamics_jacobian(self, z: np.ndarray) -> np.ndarray:
        X, U, _ = self.unpack(z)
        A, B = self.model.jacobians(X[:-1], U)
        J = self._eq_template.copy()
        J[self._rA, self._cA] = -A[1:]
        J[self._rB, self._cB] = -B
        return J

    # -- inequality rows -----------------------------------------------------------------
    def _positions(self, z: np.ndarray) -> np.ndarray:
        return z[: self.nX].reshape(self.N, self.nx)[:, :2]

    def _rows_without_slack(self, z: np.ndarray) -> np.ndarray:
        r = self.rows
        P = self._positions(z)
        d = P[r.c_stage] - r.c_centre
        circle = r.c_sign * np.hypot(d[:, 0], d[:, 1]) + r.c_const
        line = np.einsum("rk,rk->r", r.l_normal, P[r.l_stage]) + r.l_const
        return np.concatenate([circle, line])

    def inequalities(self, z: np.ndarray) -> np.ndarray:
        g = self._rows_without_slack(z)
        soft = self._slack_of_row >= 0
        g[soft] += z[self.nX + self.nU + self._slack_of_row[soft]]
        return g

    def inequality_jacobian(self, z: np.ndarray) -> np.ndarray:
        r = self.rows
        J = self._in_template.copy()
        if r.c_stage.size:
            d = self._positions(z)[r.c_stage] - r.c_centre
            dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
            J[self._c_rows[:, None], self._c_cols] = (r.c_sign / dist)[:, None] * d
        return J

    def violation(self, z: np.ndarray) -> float:
        """Largest violation of the NLP's constraints: dynamics, rows, bounds."""
        worst = float(np.max(np.abs(self.dynamics(z)), initial=0.0))
        if self.m:
            worst = max(worst, float(np.max(-self.inequalities(z), initial=0.0)))
        bound = np.maximum(self.lower - z, z - self.upper)
        return max(worst, float(np.max(bound, initial=0.0)))


class _SingleShootingNLP(_NLP):
    """The same NLP with the states eliminated: z = [u_0..u_{N-1}, slacks].

    The states are the model rolled out from q_0 (eq. 4.5, in closed form by cumulative
    sums) and their Jacobian dq_n/du_m is assembled densely, without loops over the horizon.
    No equality constraints; a hard map box is a set of rows.
    """

    def __init__(self, config, model, state, cost, rows):
        mpc = config.mpc
        self.config, self.model, self.state, self.cost, self.rows = (
            config,
            model,
            state,
            cost,
            rows,
        )
        self.N = N = mpc.horizon
        self.nx, self.nu = model.nx, model.nu
        nu = model.nu
        self.dt = mpc.dt
        self.nX, self.nU = 0, N * nu
        self.n = self.nU + rows.slacks
        self.m = rows.count
        lo, hi = np.full(self.n, -np.inf), np.full(self.n, np.inf)
        u_lo, u_hi = input_bounds(config, nu)
        if nu == 3:
            u_lo[1], u_hi[1] = -np.inf, np.inf
        lo[: self.nU], hi[: self.nU] = np.tile(u_lo, N), np.tile(u_hi, N)
        lo[self.nU :] = 0.0
        self.lower, self.upper = lo, hi
        self._before = np.arange(N + 1)[:, None] > np.arange(N)[None, :]  # (N+1, N): m < n
        self._slack_of_row = np.concatenate([rows.c_slack, rows.l_slack])
        self._stage = np.concatenate([rows.c_stage, rows.l_stage]) + 1  # state index
        self._l_rows = rows.c_stage.size + np.arange(rows.l_stage.size)
        soft = np.flatnonzero(self._slack_of_row >= 0)
        self._in_template = np.zeros((self.m, self.n))
        self._in_template[soft, self.nU + self._slack_of_row[soft]] = 1.0

    def _rollout(self, U: np.ndarray):
        """States (N+1, nx) from the inputs, and the unit directions (N, 2) of motion."""
        dt, q0 = self.dt, self.state
        X = np.empty((self.N + 1, self.nx))
        X[0] = q0
        if self.nu == 2:
            X[1:] = q0 + dt * np.cumsum(U, axis=0)
            return X, None
        X[1:, 2] = q0[2] + dt * np.cumsum(U[:, 2])
        psi = X[:-1, 2] + U[:, 1]
        e = np.column_stack([np.cos(psi), np.sin(psi)])
        X[1:, :2] = q0[:2] + dt * np.cumsum(U[:, :1] * e, axis=0)
        return X, e

    def state_jacobian(self, U: np.ndarray) -> np.ndarray:
        """dq_n/du_m, shape (N+1, nx, N, nu): nonzero for m < n."""
        N, nx, nu, dt = self.N, self.nx, self.nu, self.dt
        before = self._before
        J = np.zeros((N + 1, nx, N, nu))
        if nu == 2:
            J[:, 0, :, 0] = J[:, 1, :, 1] = dt * before
            return J
        _, e = self._rollout(U)
        side = np.column_stack([-e[:, 1], e[:, 0]])  # d e / d psi
        J[:, :2, :, 0] = dt * before[:, None, :] * e.T[None]
        J[:, :2, :, 1] = dt * before[:, None, :] * (U[:, 0:1] * side).T[None]
        # omega_k turns every later direction: dp_n/domega_k = dt (C_n - C_{k+1}), k < n
        C = np.zeros((N + 1, 2))
        C[1:] = np.cumsum(dt * U[:, 0:1] * side, axis=0)
        J[:, :2, :, 2] = dt * before[:, None, :] * (C[:, :, None] - C[1:].T[None])
        J[:, 2, :, 2] = dt * before
        return J

    def unpack(self, z: np.ndarray):
        U = z[: self.nU].reshape(self.N, self.nu)
        return self._rollout(U)[0], U, z[self.nU :]

    def pack(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        z = np.zeros(self.n)
        z[: self.nU] = np.clip(U.ravel(), self.lower[: self.nU], self.upper[: self.nU])
        if self.rows.slacks:
            short = -self._rows_without_slack(z)
            s = np.zeros(self.rows.slacks)
            soft = self._slack_of_row >= 0
            np.maximum.at(s, self._slack_of_row[soft], short[soft])
            z[self.nU :] = s
        return z

    def gradient(self, z: np.ndarray) -> np.ndarray:
        X, U, s = self.unpack(z)
        _, dX, dU = _cost_terms(self.cost, X, U)
        J = self.state_jacobian(U)
        g = np.empty(self.n)
        g[: self.nU] = (dU + np.einsum("ni,nimj->mj", dX, J)).ravel()
        g[self.nU :] = self.rows.l1 + 2.0 * self.rows.l2 * s
        return g

    def dynamics(self, z: np.ndarray) -> np.ndarray:
        return np.zeros(0)

    def _positions(self, z: np.ndarray) -> np.ndarray:
        return self.unpack(z)[0][1:, :2]

    def inequality_jacobian(self, z: np.ndarray) -> np.ndarray:
        r = self.rows
        X, U, _ = self.unpack(z)
        grad = np.empty((self.m, 2))  # d row / d p_stage
        if r.c_stage.size:
            d = X[1:, :2][r.c_stage] - r.c_centre
            dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
            grad[: r.c_stage.size] = (r.c_sign / dist)[:, None] * d
        grad[self._l_rows] = r.l_normal
        dP = self.state_jacobian(U)[self._stage, :2]  # (m, 2, N, nu)
        J = self._in_template.copy()
        J[:, : self.nU] = np.einsum("rk,rkmj->rmj", grad, dP).reshape(self.m, self.nU)
        return J


# -- the controller -------------------------------------------------------------------------
class ReferenceController(ControllerBase):
    """The per-robot MPC as the original nonlinear program, solved by SLSQP each step.

    Parameters
    ----------
    config : ControllerConfig, fixed for the controller's life (``sqp`` and the OSQP
        settings but ``residual_tolerance`` and ``max_abs_value`` do not apply)
    goal : (nx,) goal state q_goal
    robot_id : this robot's id in the messages it sends
    backend : ignored (accepted so that a factory for ``SQPController`` fits)
    solver : ``"slsqp"`` (scipy) or ``"ipopt"`` (needs cyipopt, which is optional)
    maxiter : iteration limit of the NLP solver
    ftol : SLSQP's accuracy goal, relative to the initial guess's cost (ipopt: ``tol``)
    blas_threads : threads scipy's OpenBLAS may use during a solve (restored after);
        None leaves it alone
    accept_stalled : use a point SLSQP's line search stalled at (exit mode 8) when it
        passes the residual check, as SOLVED_INACCURATE; False treats it as NUMERICAL_ERROR
    transcription : ``"multiple_shooting"`` (states are variables, eq. 4.5 as equality
        constraints) or ``"single_shooting"`` (states eliminated by the rollout)

    Attributes
    ----------
    model : the true model (``PolarKinematics`` or ``SingleIntegrator``)
    nx, nu, horizon : state and input dimensions, N
    u_min, u_max : (nu,) bounds of the model's inputs; every command lies within them
    """

    def __init__(
        self,
        config: ControllerConfig,
        goal: Sequence[float],
        robot_id: int = 0,
        backend=None,
        *,
        solver: str = "slsqp",
        maxiter: int = 300,
        ftol: float = 1e-9,
        blas_threads: int | None = 1,
        accept_stalled: bool = True,
        transcription: str = "multiple_shooting",
    ):
        if solver not in SOLVERS:
            raise ConfigError("solver", f"must be one of {SOLVERS}, got {solver!r}")
        if solver == "ipopt":
            try:
                import cyipopt  # noqa: F401
            except ImportError:
                raise ConfigError(
                    "solver", "'ipopt' needs cyipopt, which is not installed"
                ) from None
        if transcription not in TRANSCRIPTIONS:
            raise ConfigError(
                "transcription", f"must be one of {TRANSCRIPTIONS}, got {transcription!r}"
            )
        if not (isinstance(maxiter, int) and maxiter >= 1):
            raise ConfigError("maxiter", f"must be a positive integer, got {maxiter!r}")
        if not (np.isfinite(ftol) and ftol > 0):
            raise ConfigError("ftol", f"must be positive, got {ftol!r}")
        if blas_threads is not None and not (isinstance(blas_threads, int) and blas_threads >= 1):
            raise ConfigError("blas_threads", f"must be None or >= 1, got {blas_threads!r}")
        self.config = config
        self.robot_id = int(robot_id)
        self.solver, self.maxiter, self.ftol = solver, maxiter, float(ftol)
        self.blas_threads = blas_threads
        self.accept_stalled = bool(accept_stalled)
        self.transcription = transcription
        mpc = config.mpc
        self.model = make_model(config)
        self.polar = mpc.model == "polar"
        self.internal = WorldVelocityKinematics(mpc.dt) if self.polar else self.model
        self.nx, self.nu = self.model.nx, self.model.nu
        self.horizon = mpc.horizon
        self.u_min, self.u_max = input_bounds(config, self.nu)
        self._times = mpc.dt * np.arange(1, self.horizon + 1)
        self.set_goal(goal)
        self.reset()

    # -- state -----------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the plan, the warm start and the last applied input."""
        self._states: np.ndarray | None = None  # (N+1, nx)
        self._inputs: np.ndarray | None = None  # (N, nu), the model's inputs
        self._last_command = np.zeros(self.nu)
        self._sent: PlanMessage | None = None
        self._k = 0
        self._formation: dict[int, float] = {}

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The current plan: states (N+1, nx) and the model's inputs (N, nu), or None."""
        if self._states is None:
            return None
        return self._states, self._inputs.copy()

    # -- the control step ----------------------------------------------------------------
    def problem(
        self,
        state: Sequence[float],
        obstacles: Sequence[Obstacle] = (),
        messages: Sequence[PlanMessage] = (),
        k: int | None = None,
    ) -> StepProblem:
        """The constraints and formation targets ``step`` would use now (no side effects)."""
        state = self._check_state(state)
        k = self._k if k is None else int(k)
        X0, _ = self._initial_guess(state)
        return self._problem(state, obstacles, messages, k, X0)

    def step(
        self,
        state: Sequence[float],
        obstacles: Sequence[Obstacle] = (),
        messages: Sequence[PlanMessage] = (),
        k: int | None = None,
    ) -> StepResult:
        """Solve the NLP for the measured ``state`` (nx,) at control step ``k``.

        Arguments and result as ``SQPController.step``; ``qp_iterations`` counts the NLP
        solver's iterations, ``sqp_iterations`` the NLP solves (1, or 2 after a recovery
        solve), ``solver_time`` = ``solve_time`` the time inside the NLP solver (s).
        """
        t_start = time.perf_counter()
        state = self._check_state(state)
        k = self._k if k is None else int(k)
        centres, velocities, radii = obstacle_arrays(obstacles)
        predicted = predict_centres(centres, velocities, self._times)  # (K, N, 2)

        X0, U0 = self._initial_guess(state)
        problem = self._problem(state, obstacles, messages, k, X0)
        status, X, U, iterations, solver_time = self._solve(state, problem, X0, U0)
        solves, recovered = 1, False
        if not status.usable and self._states is not None:
            # as the convex controller: once more from holding still at the measured state
            X0, U0 = self._initial_guess(state, hold=True)
            problem = self._problem(state, obstacles, messages, k, X0)
            status, X, U, its, t = self._solve(state, problem, X0, U0)
            solves, recovered = 2, True
            iterations += its
            solver_time += t

        if status.usable:
            fallback, states, inputs = None, X, U
        else:
            fallback, states, inputs = self._fallback_plan(state)
        command = self._safe_command(inputs[0])
        inputs[0] = command
        self._states, self._inputs = states, inputs
        self._last_command = command
        mpc = self.config.mpc
        self._sent = make_message(
            self.config.avoidance.policy, self.robot_id, k, k * mpc.dt, states, self.horizon
        )
        self._k = k + 1
        violations = constraint_violation(
            self.config, states, predicted, radii, problem.robots, problem.formation
        )
        violations.pop("formation", None)
        return StepResult(
            command=command.copy(),
            plan_states=states.copy(),
            plan_inputs=inputs.copy(),
            status=status,
            fallback=fallback,
            qp_iterations=iterations,
            sqp_iterations=solves,
            step_time=time.perf_counter() - t_start,
            solver_time=solver_time,
            solve_time=solver_time,
            violations=violations,
            recovered=recovered and status.usable,
            message=self._sent,
            neighbours=problem.neighbours.count,
        )

    # -- pieces of the step ----------------------------------------------------------------
    def _problem(self, state, obstacles, messages, k, X0) -> StepProblem:
        centres, velocities, radii = obstacle_arrays(obstacles)
        slots = self._nearest(state, centres, radii)
        predicted = predict_centres(centres[slots], velocities[slots], self._times)
        neighbours = self._neighbours(state, messages, k)
        robots = robot_constraints(self.config, self.robot_id, neighbours, X0[1:, :2])
        formation = formation_targets(self.config, self._formation, messages, k)
        return StepProblem(predicted, radii[slots], robots, formation, neighbours)

    def _initial_guess(self, state, hold: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Previous plan shifted one step and started at ``state``; hold still if none."""
        N = self.horizon
        if self._states is None or hold:
            X = np.tile(state, (N + 1, 1))
            U = np.zeros((N, self.nu))
            if self.polar:
                U[:, 1] = self._last_command[1]
            return X, U
        X = np.concatenate([self._states[1:], self._states[-1:]])
        U = np.concatenate([self._inputs[1:], self._inputs[-1:]])
        X[0] = state
        return X, U

    def _untangle_rest(self, cost: _Cost, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Point phi along the cost-to-go's steepest descent where the guess is (nearly) at
        rest and its direction is not within 60 degrees of it: at v = 0 with a direction
        that does not descend, the guess is a KKT point of the NLP (eq. 4.5's singularity).

        ``pull`` (N, 2) is -sum_{m > n} dJ/dp_m, the descent direction of moving at step n.
        """
        if not self.polar:
            return U
        slow = U[:, 0] < self.config.mpc.speed_floor
        if not slow.any():
            return U
        _, dX, _ = _cost_terms(cost, X, U)
        pull = -np.cumsum(dX[:0:-1, :2], axis=0)[::-1]
        size = np.hypot(pull[:, 0], pull[:, 1])
        psi = X[:-1, 2] + U[:, 1]
        along = np.cos(psi) * pull[:, 0] + np.sin(psi) * pull[:, 1]
        turn = slow & (size > 1e-9) & (along < 0.5 * size)
        if not turn.any():
            return U
        U = U.copy()
        U[turn, 1] = wrap_angle(np.arctan2(pull[turn, 1], pull[turn, 0]) - X[:-1, 2][turn])
        return U

    def _solve(self, state, problem: StepProblem, X0, U0):
        """One NLP solve -> (status, states, inputs, iterations, solver time)."""
        cost = _make_cost(self.config, self.goal, self._last_command, problem.formation)
        single = self.transcription == "single_shooting"
        rows = _build_rows(self.config, problem, state, self.nu, hard_map_rows=single)
        nlp = (_SingleShootingNLP if single else _NLP)(self.config, self.model, state, cost, rows)
        U0 = self._untangle_rest(cost, X0, U0)
        z0 = nlp.pack(X0, U0)
        # ftol is absolute in SLSQP: make it relative to the initial guess's cost
        scale = 1.0 / max(1.0, abs(nlp.objective(z0)))

        def objective(z):
            return scale * nlp.objective(z)

        def gradient(z):
            return scale * nlp.gradient(z)

        constraints = []
        if not single:
            constraints.append({"type": "eq", "fun": nlp.dynamics, "jac": nlp.dynamics_jacobian})
        if nlp.m:
            constraints.append(
                {"type": "ineq", "fun": nlp.inequalities, "jac": nlp.inequality_jacobian}
            )
        bounds = [
            (None if not np.isfinite(lo) else lo, None if not np.isfinite(hi) else hi)
            for lo, hi in zip(nlp.lower, nlp.upper, strict=True)
        ]
        t0 = time.perf_counter()
        try:
            with _blas_threads(self.blas_threads):
                res, status = self._run_solver(objective, gradient, z0, bounds, constraints)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            elapsed = time.perf_counter() - t0
            return SolveStatus.NUMERICAL_ERROR, None, None, 0, elapsed
        elapsed = time.perf_counter() - t0
        z = np.asarray(res.x, dtype=float)
        iterations = int(getattr(res, "nit", 0) or 0)
        if not np.all(np.isfinite(z)) or np.max(np.abs(z)) > self.config.solver.max_abs_value:
            return SolveStatus.NUMERICAL_ERROR, None, None, iterations, elapsed
        violation = nlp.violation(z)
        if status is _STALLED:  # at the accuracy limit, or at a local infeasibility
            if violation > self.config.solver.residual_tolerance:
                status = SolveStatus.PRIMAL_INFEASIBLE
            elif self.accept_stalled:
                status = SolveStatus.SOLVED_INACCURATE
            else:
                status = SolveStatus.NUMERICAL_ERROR
        elif status.usable and violation > self.config.solver.residual_tolerance:
            status = SolveStatus.RESIDUAL_CHECK_FAILED
        X, U, _ = nlp.unpack(z)
        U = U.copy()
        if self.polar:
            U[:, 1] = wrap_angle(U[:, 1])
        U = np.clip(U, self.u_min, self.u_max)
        return status, X.copy(), U, iterations, elapsed

    def _run_solver(self, objective, gradient, z0, bounds, constraints):
        """Call the NLP solver -> (its result, the mapped SolveStatus)."""
        if self.solver == "ipopt":
            from cyipopt import minimize_ipopt

            res = minimize_ipopt(
                objective,
                z0,
                jac=gradient,
                bounds=bounds,
                constraints=constraints,
                tol=self.ftol,
                options={"max_iter": self.maxiter, "print_level": 0, "sb": "yes"},
            )
            return res, _IPOPT_STATUS.get(int(res.status), SolveStatus.NUMERICAL_ERROR)
        res = minimize(
            objective,
            z0,
            jac=gradient,
            method="SLSQP",
            bounds=bounds,
            constraints=constraints,
            options={"maxiter": self.maxiter, "ftol": self.ftol},
        )
        if int(res.status) == 8:  # positive directional derivative for linesearch
            return res, _STALLED
        return res, _SLSQP_STATUS.get(int(res.status), SolveStatus.NUMERICAL_ERROR)

    def _fallback_plan(self, state) -> tuple[str, np.ndarray, np.ndarray]:
        """``SQPController``'s fallback: the previous plan's internal inputs shifted one
        step with a braking tail, re-predicted from the measured state; braking when none
        is left. Returns (kind, states (N+1, nx), the model's inputs (N, nu))."""
        N = self.horizon
        if self._inputs is None:
            internal = np.zeros((N, self.nu))
            kind = "brake"
        else:
            previous = self._inputs
            if self.polar:  # the controller keeps world velocities, not (v, phi)
                previous = to_world_velocity(self._states[:-1, 2], previous)
            internal = np.concatenate([previous[1:], np.zeros((1, self.nu))])
            kind = "shifted_plan" if np.any(internal) else "brake"
        states = np.empty((N + 1, self.nx))
        states[0] = state
        for n in range(N):
            states[n + 1] = self.internal.step(states[n], internal[n])
        if self.polar:
            return kind, states, to_polar(states[:-1, 2], internal, self._last_command[1])
        return kind, states, internal


__all__ = [
    "FormationTargets",
    "ReferenceController",
    "RobotCircles",
    "StepProblem",
    "constraint_violation",
    "formation_targets",
    "nonlinear_cost",
    "robot_constraints",
]

"""The true problem, written once: nonlinear cost, constraint violations and the merit.

Every controller here is scored against the same nonlinear problem (thesis eq. 4.10 with
the costs 4.6, 4.9 and 4.14 and the constraints 4.8c, 4.11a, 4.12/4.13):

- ``nonlinear_cost``: the cost the reference's NLP minimises and the convex controller's
  QP approximates;
- ``violations``: the largest violation (m) of each true constraint class by a plan, the
  figures ``StepResult.violations`` and ``compare`` report;
- ``merit``: the cost plus the slack penalties of the QP's relaxation (``slack_weight``)
  on the true violations, row by row; the converged SQP accepts a step only if it lowers
  it.

The pieces of the cost (``Cost``, ``make_cost``, ``cost_terms``) also give the reference's
NLP its value and analytic gradient.
"""

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from linearize.angles import wrap_angle, wrap_float
from sqp_formation.config import ControllerConfig, Relaxation
from sqp_formation.errors import DimensionError
from sqp_formation.messages import HEADING_COLUMN
from sqp_formation.problem import FormationTargets, RobotCircles, has_heading
from sqp_formation.subproblem import HalfPlaneTerms

HARD_WEIGHT = 1e6
"""l1 weight (per m) the merit puts on a violated row of a hard class."""


# -- the true cost (eqs. 4.6, 4.9, 4.14) --------------------------------------------------------
@dataclass(frozen=True)
class Cost:
    """Weights and references of the true cost of one step (eqs. 4.6, 4.9, 4.14).

    Attributes
    ----------
    polar : the polar model (heading wrapped, phi wrapped); False: single integrator
    goal : (nx,) goal state
    W : (N+1, nx) state weights, Q for n < N and Q_f for n = N
    R : (nu,) input weights
    E : (N, nu) effort weights R_eff per Delta u_n (the Delta phi_0 weight 0 when dropped)
    last : (nu,) the last applied command u_{-1}
    theirs : (F, N, 2) formation neighbours' positions at k+1..k+N (m), or None
    theirs_heading : (F, N) their headings (rad), or None
    desired : (F, 1) desired distances d_ij (m), or None
    S0 : (F, N) distance weight where the neighbour's sample is valid, else 0; or None
    S1 : (F, N) heading weight where valid, else 0 (polar model); or None
    """

    polar: bool
    goal: np.ndarray
    W: np.ndarray
    R: np.ndarray
    E: np.ndarray
    last: np.ndarray
    theirs: np.ndarray | None
    theirs_heading: np.ndarray | None
    desired: np.ndarray | None
    S0: np.ndarray | None
    S1: np.ndarray | None


def make_cost(
    config: ControllerConfig,
    goal: Sequence[float],
    last_command: Sequence[float],
    formation: FormationTargets | tuple | None,
) -> Cost:
    """The weights of the true cost for one step.

    Parameters
    ----------
    config : the configuration (weights, horizon N, speed floor, formation weights)
    goal : (nx,) goal state; nx = 3 means the polar model
    last_command : (nu,) the command applied before this step (u_{-1})
    formation : ``FormationTargets`` (or the triple ``(desired, states, valid)``) of the
        formation neighbours, or None for no formation cost

    Returns
    -------
    The ``Cost`` that ``cost_terms`` evaluates.
    """
    mpc, N = config.mpc, config.mpc.horizon
    goal = np.asarray(goal, dtype=float)
    last = np.asarray(last_command, dtype=float)
    polar = goal.size == 3
    if polar:
        w, wf = np.array(mpc.state_weight), np.array(mpc.terminal_weight)
        R, e = np.array(mpc.input_weight), np.array(mpc.effort_weight)
    else:
        w, wf = np.array(mpc.state_weight[:2]), np.array(mpc.terminal_weight[:2])
        R, e = np.full(2, mpc.input_weight[0]), np.full(2, mpc.effort_weight[0])
    E = np.tile(e, (N, 1))
    if polar and last[0] < mpc.speed_floor:
        E[0, 1] = 0.0  # phi is undefined at rest: no Delta phi_0 (as the controller)
    theirs = heading = desired = S0 = S1 = None
    if formation is not None:
        desired_, states, valid = formation
        states = np.asarray(states, dtype=float)
        valid = np.asarray(valid, dtype=bool)
        if states.ndim != 3 or states.shape[1] != N or valid.shape != states.shape[:2]:
            raise DimensionError(
                f"formation: expected states (F, {N}, nx) and valid (F, {N}), "
                f"got {states.shape} and {valid.shape}"
            )
        theirs = states[..., :2]
        desired = np.asarray(desired_, dtype=float).reshape(-1, 1)
        S0 = config.formation.weight * valid
        if polar and has_heading(states):
            heading = states[..., HEADING_COLUMN]
            S1 = config.formation.heading_weight * valid
    return Cost(
        polar,
        goal,
        np.vstack([np.tile(w, (N, 1)), wf]),
        R,
        E,
        last,
        theirs,
        heading,
        desired,
        S0,
        S1,
    )


def cost_terms(c: Cost, X: np.ndarray, U: np.ndarray, gradient: bool = True):
    """True cost of a plan and its gradient.

    Parameters
    ----------
    c : the step's ``Cost`` (``make_cost``)
    X : (N+1, nx) states q_0..q_N
    U : (N, nu) the model's inputs u_0..u_{N-1}
    gradient : also return the gradients

    Returns
    -------
    (value, dX, dU): the cost and its gradients (N+1, nx) and (N, nu), None when
    ``gradient`` is False. The derivative of ``wrap`` is taken as 1 (it is, except on its
    jumps at +-pi, where the squared terms have a kink).
    """
    err = X - c.goal
    if c.polar:
        err[:, 2] = wrap_angle(X[:, 2] - c.goal[2])
    value = float(np.sum(c.W * err * err))
    Uw = U
    if c.polar:
        Uw = U.copy()
        Uw[:, 1] = wrap_angle(U[:, 1])
    value += float(np.sum(c.R * Uw * Uw))
    D = np.diff(U, axis=0, prepend=c.last[None])
    if c.polar:
        D[:, 1] = wrap_angle(D[:, 1])
    value += float(np.sum(c.E * D * D))
    diff = dist = gap = hgap = None
    if c.theirs is not None:
        diff = X[None, 1:, :2] - c.theirs  # (F, N, 2)
        dist = np.hypot(diff[..., 0], diff[..., 1])
        gap = dist - c.desired
        value += float(np.sum(c.S0 * gap * gap))
        if c.S1 is not None:
            hgap = wrap_angle(X[None, 1:, 2] - c.theirs_heading)
            value += float(np.sum(c.S1 * hgap * hgap))
    if not gradient:
        return value, None, None
    dX = 2.0 * c.W * err
    dU = 2.0 * c.R * Uw
    dD = 2.0 * c.E * D
    dU += dD
    dU[:-1] -= dD[1:]
    if diff is not None:
        scale = 2.0 * c.S0 * gap / np.maximum(dist, 1e-12)
        dX[1:, :2] += np.sum(scale[..., None] * diff, axis=0)
        if hgap is not None:
            dX[1:, 2] += np.sum(2.0 * c.S1 * hgap, axis=0)
    return value, dX, dU


def _direction_at_low_speed(U: np.ndarray, last_command: np.ndarray, rest_speed: float):
    """Inputs whose phi, at speeds below ``rest_speed``, blends into the previous stage's.

    phi is undefined at rest, and a QP plan's phi at a crawl is solver noise, so a plan is
    scored with phi_n' = phi_{n-1}' + s(v_n) wrap(phi_n - phi_{n-1}'), phi_{-1}' the last
    command's: s = 1 at v_n >= rest_speed (the plan's own phi), s = 0 at
    v_n <= rest_speed / 2 (phi held, as a robot at rest keeps it), and a smoothstep in
    between. The blend keeps the cost continuous in the speed (a hard hold at one speed
    makes the cost jump when a stage's speed crosses it, which stalls a merit-based SQP).
    """
    v = U[:, 0]
    slow = v < rest_speed
    if not slow.any():
        return U
    lower = 0.5 * rest_speed
    s = np.clip((v - lower) / (rest_speed - lower), 0.0, 1.0)
    s = s * s * (3.0 - 2.0 * s)
    U = U.copy()
    phi = U[:, 1]
    for n in np.flatnonzero(slow):  # in order: a slow stage may follow a blended one
        previous = float(phi[n - 1]) if n else float(last_command[1])
        phi[n] = previous + s[n] * wrap_float(float(phi[n]) - previous)
    return U


def nonlinear_cost(
    config: ControllerConfig,
    goal: Sequence[float],
    states: np.ndarray,
    inputs: np.ndarray,
    last_command: Sequence[float],
    formation: FormationTargets | tuple | None = None,
    rest_speed: float = 0.0,
) -> float:
    """The true (nonlinear) MPC cost of a plan, without slack terms.

    Navigation (eq. 4.6, the heading error and phi wrapped to (-pi, pi]), effort (eq. 4.9
    from n = 0, against the last command; no Delta phi_0 when the last speed is below
    ``speed_floor``) and formation (eq. 4.14, over the valid aligned samples).

    Parameters
    ----------
    config : the controllers' configuration (weights, horizon N, speed floor)
    goal : (nx,) goal state
    states : (N+1, nx) plan states q_0..q_N (q_0 the measured state)
    inputs : (N, nu) plan inputs in the model's inputs, (v, phi, omega) for the polar model
    last_command : (nu,) the command applied before this step (u_{-1})
    formation : ``FormationTargets`` (or the triple ``(desired, states, valid)``) of the
        formation neighbours, or None for no formation cost
    rest_speed : polar model: below this speed (m/s) phi blends continuously into the
        previous stage's (the last command's before step 0), fully held at half of it:
        phi is undefined at rest, and a QP plan's phi at a crawl is solver noise (see
        ``_direction_at_low_speed``). 0 (the default) evaluates the plan as given

    Returns
    -------
    The cost (dimensionless, the weights' units).
    """
    goal = np.asarray(goal, dtype=float)
    nx, N = goal.size, config.mpc.horizon
    nu = 3 if nx == 3 else 2
    X = np.asarray(states, dtype=float)
    U = np.asarray(inputs, dtype=float)
    last = np.asarray(last_command, dtype=float)
    if X.shape != (N + 1, nx) or U.shape != (N, nu) or last.shape != (nu,):
        raise DimensionError(
            f"expected states ({N + 1}, {nx}), inputs ({N}, {nu}), last_command ({nu},); "
            f"got {X.shape}, {U.shape}, {last.shape}"
        )
    if nx == 3 and rest_speed > 0:
        U = _direction_at_low_speed(U, last, rest_speed)
    return cost_terms(make_cost(config, goal, last, formation), X, U, gradient=False)[0]


# -- the true constraints, as shortfalls per row and step -----------------------------------
def _circle_shortfall(pos: np.ndarray, centres: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """reach - ||p_n - c_n||, (K, N): how far positions (N, 2) are inside circles of
    radius ``reach`` (K,) around ``centres`` (K, N, 2) (eq. 4.11a, 4.13), m."""
    d = pos[None] - centres
    return reach[:, None] - np.hypot(d[..., 0], d[..., 1])


def _robot_shortfall(robots: HalfPlaneTerms | RobotCircles, pos: np.ndarray) -> np.ndarray:
    """(S, N) shortfall of the robot rows (m): offset - normal . p_n for half-planes
    (eq. 4.12), 2 r_safety - ||p_n - p_j(n)|| for circles."""
    if isinstance(robots, RobotCircles):
        d = pos[None] - robots.centres
        return robots.radius - np.hypot(d[..., 0], d[..., 1])
    return robots.offset - np.einsum("snk,nk->sn", robots.normal, pos)


@functools.lru_cache(maxsize=64)
def _map_box(bounds: tuple) -> tuple[np.ndarray, np.ndarray]:
    """The corners (lo, hi) of ``mpc.map_bounds`` as arrays, made once per box."""
    (xmin, xmax), (ymin, ymax) = bounds
    return np.array([xmin, ymin]), np.array([xmax, ymax])


def _largest(values: np.ndarray) -> float:
    """The largest entry of ``values`` (NaN if any entry is NaN, as ``ndarray.max``):
    argmax returns the first NaN's index, and it costs less than the reduction."""
    return values.flat[values.argmax()]


def _map_excess(box: tuple[np.ndarray, np.ndarray], pos: np.ndarray) -> np.ndarray:
    """(N, 2) how far positions (N, 2) are outside the map ``box`` = (lo, hi) (2,) each
    (``_map_box`` of ``mpc.map_bounds``; eq. 4.8c), per coordinate (m)."""
    lo, hi = box
    return np.maximum(lo - pos, pos - hi)


def _band_excess(band: float, pos: np.ndarray, formation) -> np.ndarray:
    """(F, N) | ||p_n - p_j(n)|| - d_ij | - band, the formation band's excess (m)."""
    desired, theirs, _ = formation
    d = pos[None] - np.asarray(theirs)[..., :2]
    desired = np.asarray(desired, dtype=float)
    return np.abs(np.hypot(d[..., 0], d[..., 1]) - desired[:, None]) - band


def slack_weight(relaxation: Relaxation, price: np.ndarray | None = None):
    """The l1 weight of a violated row of a class (per m).

    Parameters
    ----------
    relaxation : the class's relaxation: a soft class's rows cost ``l1_weight`` (and
        ``l2_weight`` per m^2), a hard class's the merit's ``HARD_WEIGHT``
    price : the rows' own factor on ``l1_weight`` (``avoidance.give_way``), or None

    Returns
    -------
    The weight: a float, or an array shaped like ``price``.
    """
    if not relaxation.soft:
        return HARD_WEIGHT
    if price is None:
        return relaxation.l1_weight
    return relaxation.l1_weight * price


def _penalty(v: np.ndarray, relaxation: Relaxation, price: np.ndarray | None = None) -> float:
    """l1 v + l2 v^2 summed over the rows' violations v = max(shortfall, 0), (..., N)."""
    v = np.maximum(v, 0.0)
    l1 = slack_weight(relaxation, price)
    return float((l1 * v).sum() + relaxation.l2_weight * (v * v).sum())


class Violations:
    """The largest violation (m) of each true constraint class by a plan, at steps 1..N,
    with the configuration's constants read once (a controller calls it every step).

    Parameters
    ----------
    config : the configuration (r_safety, map bounds, formation band and weight)
    """

    def __init__(self, config: ControllerConfig):
        self._keep_out = config.robot.safety_radius
        box = config.mpc.map_bounds
        self._box = None if box is None else _map_box(box)
        self._band = config.formation.band
        self._formation_weighted = config.formation.weight > 0

    def __call__(
        self,
        states: np.ndarray,
        centres: np.ndarray | None = None,
        radii: np.ndarray | None = None,
        robots: HalfPlaneTerms | RobotCircles | None = None,
        formation: FormationTargets | tuple | None = None,
    ) -> dict[str, float]:
        """The violations of the plan ``states`` (N+1, nx): see ``violations``, whose
        parameters these are after ``config``."""
        out = {"obstacle": 0.0, "map": 0.0, "robot": 0.0}
        pos = np.asarray(states, dtype=float)[1:, :2]
        if centres is not None and radii is not None and len(radii):
            reach = np.asarray(radii) + self._keep_out
            short = _circle_shortfall(pos, np.asarray(centres), reach)
            out["obstacle"] = max(0.0, float(_largest(short)))
        if self._box is not None:
            out["map"] = max(0.0, float(_largest(_map_excess(self._box, pos))))
        if robots is not None and np.count_nonzero(robots.active):
            short = _robot_shortfall(robots, pos)
            out["robot"] = max(0.0, float(_largest(np.where(robots.active, short, -np.inf))))
        if self._band is not None and formation is not None:
            err = _band_excess(self._band, pos, formation)
            active = np.asarray(formation[2], bool) & self._formation_weighted
            out["formation"] = float(max(0.0, np.max(err, where=active, initial=0.0)))
        return out


def violations(
    config: ControllerConfig,
    states: np.ndarray,
    centres: np.ndarray | None = None,
    radii: np.ndarray | None = None,
    robots: HalfPlaneTerms | RobotCircles | None = None,
    formation: FormationTargets | tuple | None = None,
) -> dict[str, float]:
    """Largest violation (m) of each true constraint class by a plan, at steps 1..N.

    Parameters
    ----------
    config : the configuration (r_safety, map bounds, formation band)
    states : (N+1, nx) plan states q_0..q_N
    centres : (K, N, 2) obstacle centres predicted at k+1..k+N, or None (the default) for
        no obstacle
    radii : (K,) obstacle radii (m), without r_safety (added here); None for no obstacle
    robots : the robot rows: ``HalfPlaneTerms`` (the QP's, e.g. a subproblem's
        ``halfplanes["robot"]``), ``RobotCircles`` (the reference's one-sided circles), or
        None (the default) for none
    formation : ``FormationTargets`` for the band |d - d_ij| <= band, over its valid
        samples (with ``formation.weight > 0``); only when ``config.formation.band`` is set

    Returns
    -------
    {"obstacle": ..., "map": ..., "robot": ...}, each >= 0 (0 when satisfied), plus
    "formation" when the band applies.
    """
    return Violations(config)(states, centres, radii, robots, formation)


def merit(
    config: ControllerConfig,
    goal: np.ndarray,
    states: np.ndarray,
    inputs: np.ndarray,
    last_command: np.ndarray,
    centres: np.ndarray,
    radii: np.ndarray,
    robots: HalfPlaneTerms | RobotCircles | None,
    formation: FormationTargets | tuple | None,
) -> float:
    """True nonlinear cost of a plan plus the QP's own slack penalties on its true
    violations, row by row: l1 v + l2 v^2 per obstacle circle, robot row, map bound and
    formation band row at each step (``slack_weight``; hard classes ``HARD_WEIGHT``).

    Parameters
    ----------
    config : the configuration (weights, r_safety, relaxation, map bounds, band)
    goal : (nx,) goal state
    states : (N+1, nx) plan states q_0..q_N
    inputs : (N, nu) the plan's model inputs ((v, phi, omega) for the polar model)
    last_command : (nu,) the command applied before this step
    centres : (S, N, 2) centres of the obstacles given a slot, k+1..k+N (m)
    radii : (S,) their radii (m), without r_safety
    robots : the robot rows (``HalfPlaneTerms``, priced by their ``price``) or None
    formation : the formation neighbours' aligned plans or None

    Returns
    -------
    The merit (the cost's units); the cost is scored with phi blended below
    ``mpc.speed_floor`` (``nonlinear_cost``'s ``rest_speed``).
    """
    value = nonlinear_cost(
        config, goal, states, inputs, last_command, formation, rest_speed=config.mpc.speed_floor
    )
    rel = config.relaxation
    pos = states[1:, :2]
    if radii.size:
        short = _circle_shortfall(pos, centres, radii + config.robot.safety_radius)
        value += _penalty(short, rel.obstacle)
    if robots is not None and robots.active.any():
        short = _robot_shortfall(robots, pos)
        price = getattr(robots, "price", None)
        value += _penalty(np.where(robots.active, short, 0.0), rel.robot, price)
    if config.mpc.map_bounds is not None:
        value += _penalty(_map_excess(_map_box(config.mpc.map_bounds), pos).T, rel.map)
    band = config.formation.band
    if band is not None and formation is not None:
        err = _band_excess(band, pos, formation)
        value += _penalty(np.where(formation[2], err, 0.0), rel.formation)
    return float(value)


__all__ = [
    "HARD_WEIGHT",
    "Cost",
    "Violations",
    "cost_terms",
    "make_cost",
    "merit",
    "nonlinear_cost",
    "slack_weight",
    "violations",
]

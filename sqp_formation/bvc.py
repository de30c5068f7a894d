"""Buffered Voronoi Cell baseline (Zhou et al., RA-L 2017; the thesis's §5.2).

Each step robot i builds its buffered Voronoi cell from the neighbours' shared positions:
for each neighbour j the half-plane n_ij . p <= n_ij . m_ij - r_safety (n_ij the unit vector
towards j, m_ij the mid-point), and for each obstacle the half-plane tangent to its
keep-out circle (r_obstacle + r_safety) facing the robot. The goal is projected into the
cell (an exact 2-D projection over the cell's vertices and faces) and the robot flies
straight at the projected point, as fast as ``v_max`` allows and without overshooting it.
If the robot is stuck on a face of its cell away from the goal for ``stuck_steps`` steps,
the right-hand rule moves its target along that face to the right (the deadlock escape).

Because both robots of a pair keep out of the same buffered bisector, a pair that moves
within its cells stays 2 r_safety apart. It shares positions only (one package): the
position its command takes it to, which is where the neighbours find it when they read
the message one step later.
"""

import time
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from linearize.angles import wrap_angle
from sqp_formation import truth
from sqp_formation.config import ControllerConfig
from sqp_formation.controller_base import ControllerBase
from sqp_formation.messages import PlanMessage, SharingPolicy
from sqp_formation.obstacles import Obstacle, obstacle_arrays, predict_centres
from sqp_formation.results import StepResult
from sqp_formation.status import SolveStatus

_POSITION = SharingPolicy("position")


def cell_corners(normals: np.ndarray, offsets: np.ndarray, pairs=None) -> np.ndarray:
    """The intersections (P, 2) of every two non-parallel face lines of the cell
    {p : normals @ p <= offsets} (m), feasible or not: ``project_into_cell``'s vertex
    candidates, which depend on the cell only.

    Parameters
    ----------
    normals : (K, 2) the cell's face normals
    offsets : (K,) the faces' offsets (m)
    pairs : (i, j) int arrays (P,) of the face pairs to intersect; None: every pair i < j
    """
    K = normals.shape[0]
    if K < 2:
        return np.zeros((0, 2))
    i, j = _pairs(K) if pairs is None else pairs
    # per pair the system [n_i; n_j] p = [o_i; o_j]
    first, second = normals[i], normals[j]
    a11, a12, a21, a22 = first[:, 0], first[:, 1], second[:, 0], second[:, 1]
    ok = np.abs(a11 * a22 - a12 * a21) > 1e-12
    if not ok.all():
        if not ok.any():
            return np.zeros((0, 2))
        a11, a12, a21, a22, i, j = a11[ok], a12[ok], a21[ok], a22[ok], i[ok], j[ok]
    return _solve_2x2(a11, a12, a21, a22, offsets[i], offsets[j])


def cell_ring(point: np.ndarray, radius: float, normals: np.ndarray, offsets: np.ndarray):
    """The faces around the cell {p : normals @ p <= offsets} within the square of
    half-width ``radius`` around ``point`` (m), in order: a list of face indices, -1 for
    an edge of the square, or None when the cell has no point in the square.

    The square is clipped by each face in turn (Sutherland-Hodgman, each edge of the
    polygon tagged with the face it lies on). The polygon left is the cell within the
    square, and it is the intersection of its own edges' half-planes: a face not in the
    ring changes the cell nowhere in the square, and the cell's vertices in the square are
    the intersections of consecutive faces of the ring. O(K V) for V vertices, against the
    K^2 / 2 corners of ``cell_corners``.

    Parameters
    ----------
    point : (2,) the square's centre (m)
    radius : its half-width (m), > 0
    normals : (K, 2) the cell's face normals, pointing out of the cell
    offsets : (K,) the faces' offsets (m)
    """
    x, y = float(point[0]), float(point[1])
    poly = [(x - radius, y - radius), (x + radius, y - radius)]
    poly += [(x + radius, y + radius), (x - radius, y + radius)]
    tags = [-1, -1, -1, -1]  # the face each edge (vertex i to i + 1) lies on
    for f, ((nx, ny), o) in enumerate(zip(normals.tolist(), offsets.tolist(), strict=True)):
        side = [nx * px + ny * py - o for px, py in poly]  # > 0: outside this face
        if max(side) <= 0.0:
            continue  # the polygon is inside: the face cuts nothing (yet)
        if min(side) > 0.0:
            return None  # nothing of the cell in the square
        new, new_tags = [], []
        for i, (a, sa) in enumerate(zip(poly, side, strict=True)):
            j = (i + 1) % len(poly)
            b, sb = poly[j], side[j]
            if sa <= 0.0:
                new.append(a)
                new_tags.append(tags[i])
            if (sa <= 0.0) != (sb <= 0.0):  # the edge crosses the face's line
                t = sa / (sa - sb)
                new.append((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])))
                new_tags.append(f if sa <= 0.0 else tags[i])  # leaving: along the face
        poly, tags = new, new_tags
    return tags


@lru_cache(maxsize=64)
def _pairs(k: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.triu_indices(k, 1)``, read-only: every pair i < j of k faces (made once per k;
    numpy builds them through a k x k mask at every call)."""
    i, j = np.triu_indices(k, 1)
    i.setflags(write=False)
    j.setflags(write=False)
    return i, j


def _solve_2x2(a11, a12, a21, a22, b1, b2) -> np.ndarray:
    """Solutions (P, 2) of the P systems [[a11, a12], [a21, a22]] x = [b1, b2] (arrays (P,)).

    LU with partial pivoting, as LAPACK's ``dgesv`` (behind ``np.linalg.solve``) does it:
    the row with the larger |first entry| is the pivot, whose reciprocal scales the other
    row's multiplier. The same operations in the same order, so the result is the one
    ``np.linalg.solve`` gives here bit for bit (tests/test_bvc.py checks it on random
    systems), without its per-call cost on tiny batches.
    """
    swap = np.abs(a21) > np.abs(a11)  # LAPACK keeps the first row on a tie
    p11, p12, c1 = np.where(swap, a21, a11), np.where(swap, a22, a12), np.where(swap, b2, b1)
    q11, q12, c2 = np.where(swap, a11, a21), np.where(swap, a12, a22), np.where(swap, b1, b2)
    multiplier = q11 * (1.0 / p11)
    out = np.empty((p11.size, 2))
    x2 = out[:, 1]
    np.divide(c2 - multiplier * c1, q12 - multiplier * p12, out=x2)
    np.divide(c1 - p12 * x2, p11, out=out[:, 0])
    return out


def project_into_cell(goal: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Closest point to ``goal`` (2,) in {p : normals @ p <= offsets}, normals (K, 2):
    ``project_into_cells`` of one goal; ``goal`` itself (a copy) when K = 0.

    Parameters
    ----------
    goal : (2,) the point to project (m)
    normals : (K, 2) the cell's face normals, pointing out of the cell
    offsets : (K,) the faces' offsets (m): the cell is normals @ p <= offsets
    """
    if normals.shape[0] == 0:
        return goal.copy()
    return project_into_cells(goal[None], normals, offsets)[0]


def project_into_cells(
    goals: np.ndarray, normals: np.ndarray, offsets: np.ndarray, corners=None
) -> np.ndarray:
    """Closest points (G, 2) to ``goals`` (G, 2) in one cell {p : normals @ p <= offsets},
    normals (K, 2), K >= 1.

    Exact for the 2-D polygon: each goal itself, its projection on a face, or a vertex
    (two faces), whichever is feasible and nearest; where the cell is empty (cannot happen
    for a robot inside its own cell) the least-violating candidate. The goals are stacked
    (numpy's stacked matmul rounds each goal's products as that goal's own), so a goal
    gets the same bits alone as among others.

    Parameters
    ----------
    goals : (G, 2) the points to project (m)
    normals : (K, 2) the cell's face normals, pointing out of the cell
    offsets : (K,) the faces' offsets (m): the cell is normals @ p <= offsets
    corners : (P, 2) the vertex candidates, if known to include the cell's vertices
        (``cell_ring``); None: every pair's (``cell_corners``)
    """
    K = normals.shape[0]
    if corners is None:
        corners = cell_corners(normals, offsets)  # one cell for every goal
    along = (normals[None] @ goals[:, :, None])[..., 0]  # normals @ goal, (G, K)
    # per goal: the goal, its projections on each face's line, the cell's corners
    points = np.empty((goals.shape[0], 1 + K + corners.shape[0], 2))
    points[:, 0] = goals
    points[:, 1 : 1 + K] = goals[:, None] - (along - offsets)[:, :, None] * normals
    points[:, 1 + K :] = corners
    excess = (points @ normals.T - offsets).max(axis=2)
    feasible = excess <= 1e-9
    away = points - goals[:, None]
    # np.linalg.norm(away, axis=2), without its dispatch; infeasible points never nearest
    distance = np.where(feasible, np.sqrt(np.add.reduce(away * away, axis=2)), np.inf)
    pick = np.where(feasible.any(axis=1), distance.argmin(axis=1), excess.argmin(axis=1))
    return points[np.arange(pick.size), pick]


def _predicted(obstacles, horizon: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The obstacles' centres (K, N, 2) predicted at k+1..k+N and their radii (K,)."""
    centres, velocities, radii = obstacle_arrays(obstacles)
    return predict_centres(centres, velocities, dt * np.arange(1, horizon + 1)), radii


class BVCController(ControllerBase):
    """The BVC baseline with the controller interface of ``SQPController``.

    Parameters
    ----------
    config : ControllerConfig (robot geometry, v_max, omega_max, dt, horizon for messages)
    goal : (nx,) goal state
    robot_id : this robot's id in the messages it sends
    backend : ignored (BVC solves no QP); accepted so that a factory can build any controller
        with the same arguments
    stuck_steps : steps without progress on a face before the right-hand rule
    """

    def __init__(
        self,
        config: ControllerConfig,
        goal: Sequence[float],
        robot_id: int = 0,
        backend=None,
        stuck_steps: int = 3,
    ):
        self._setup(config, robot_id)
        self.stuck_steps = int(stuck_steps)
        self._violations = truth.Violations(config)
        self.set_goal(goal)
        self.reset()

    def reset(self) -> None:
        """Forget the plan, the last command, the deadlock counter and the step."""
        super().reset()
        self._stuck = 0

    def cell(self, state, obstacles=(), messages=()) -> tuple[np.ndarray, np.ndarray]:
        """The buffered Voronoi cell as half-planes normals (K, 2) . p <= offsets (K,).

        Parameters
        ----------
        state : (nx,) my measured state; its position (x, y) is the cell's site (m)
        obstacles : ``Obstacle`` objects; each adds the half-plane tangent to its keep-out
            circle (r_obstacle + r_safety) facing me
        messages : the neighbours' ``PlanMessage`` objects; each within
            ``communication_radius`` adds its buffered bisector (my own is skipped)

        Returns
        -------
        normals, offsets : (K, 2) and (K,); K = 0 for an unconstrained robot
        """
        p = np.asarray(state, dtype=float)[:2]
        rs = self.config.robot.safety_radius
        normals, offsets = [], []
        radius2 = self.config.avoidance.communication_radius**2
        for m in messages:
            if m.sender == self.robot_id:
                continue
            q = m.states[0, :2]
            d = q - p
            dist = float(np.hypot(*d))
            if dist < 1e-9 or dist * dist > radius2:
                continue
            n = d / dist
            normals.append(n)
            offsets.append(n @ (0.5 * (p + q)) - rs)
        centres, _, radii = obstacle_arrays(obstacles)
        for c, r in zip(centres, radii, strict=True):
            d = p - c
            dist = float(np.hypot(*d))
            n = d / max(dist, 1e-9)
            normals.append(-n)  # -n . p <= -(n . c + r + rs)
            offsets.append(-(n @ c + r + rs))
        if not normals:
            return np.zeros((0, 2)), np.zeros(0)
        return np.array(normals), np.array(offsets)

    def step(
        self,
        state: Sequence[float],
        obstacles: Sequence[Obstacle] = (),
        messages: Sequence[PlanMessage] = (),
        k: int | None = None,
    ) -> StepResult:
        """Fly towards the goal projected into the buffered Voronoi cell.

        Parameters
        ----------
        state : (nx,) measured state
        obstacles : ``Obstacle`` objects as seen now
        messages : the neighbours' ``PlanMessage`` objects as received (positions only)
        k : control step; one more than the previous call's by default

        Returns
        -------
        ``StepResult``: the command, a plan that holds the state this command reaches, and
        the message to share (that state)
        """
        t_start = time.perf_counter()
        state = self._check_state(state)
        k = self._k if k is None else int(k)
        dt, v_max = self.config.mpc.dt, self.config.mpc.v_max
        p, g = state[:2], self.goal[:2]
        normals, offsets = self.cell(state, obstacles, messages)
        t_solve = time.perf_counter()
        target = project_into_cell(g, normals, offsets)
        to_goal = g - p
        far = np.hypot(*to_goal) > self.config.robot.radius
        if far and np.hypot(*(target - p)) < 0.05 * v_max * dt:
            self._stuck += 1
        else:
            self._stuck = 0
        if self._stuck >= self.stuck_steps and normals.shape[0]:
            # right-hand rule: along the blocking face, to the right of the goal direction
            right = np.array([to_goal[1], -to_goal[0]]) / np.hypot(*to_goal)
            target = project_into_cell(p + v_max * dt * right, normals, offsets)
        solve_time = time.perf_counter() - t_solve
        move = target - p
        dist = float(np.hypot(*move))
        speed = min(v_max, dist / dt)
        velocity = move / dist * speed if dist > 1e-12 else np.zeros(2)
        if self.polar:
            heading_error = wrap_angle(self.goal[2] - state[2])
            omega = np.clip(
                heading_error / dt, -self.config.mpc.omega_max, self.config.mpc.omega_max
            )
            phi = (
                np.arctan2(velocity[1], velocity[0]) - state[2]
                if speed > 0
                else self._last_command[1]
            )
            command = np.array([speed, wrap_angle(phi), omega])
        else:
            command = velocity
        command = self._safe_command(command)
        self._last_command = command
        plan = np.tile(state, (self.horizon + 1, 1))
        plan[1:] = self.model.step(state, command)  # where this command takes it, held
        inputs = np.tile(command, (self.horizon, 1))
        self._states, self._inputs = plan, inputs
        # share where this command puts me at k+1: the neighbours read it at k+1, so the
        # cells they build then are from where I am, not from where I was
        self._send(_POSITION, k, plan[1:], self.horizon - 1)
        return StepResult(
            command=command.copy(),
            plan_states=plan,
            plan_inputs=inputs,
            status=SolveStatus.SOLVED,
            fallback=None,
            qp_iterations=0,
            sqp_iterations=0,
            step_time=time.perf_counter() - t_start,
            solver_time=solve_time,
            solve_time=solve_time,
            violations=self._violations(plan, *_predicted(obstacles, self.horizon, dt)),
            message=self._sent,
            neighbours=int(normals.shape[0]),
        )

"""Buffered Voronoi Cell baseline (Zhou et al., RA-L 2017; the thesis's §5.2).

Each step robot i builds its buffered Voronoi cell from the neighbours' shared positions:
for each neighbour j the half-plane n_ij . p <= n_ij . m_ij - r_safety (n_ij the unit vector
towards j, m_ij the mid-point), and for each obstacle the half-plane tangent to its
keep-out circle (r_obstacle + r_safety) facing the robot. The goal is projected into the
cell (an exact 2-D projection over the cell's vertices and faces; through the faces near
the robot, ``project_into_large_cell``, for a cell of more than ``DIRECT_FACES`` faces) and
the robot flies straight at the projected point, as fast as ``v_max`` allows and without
overshooting it.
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

DIRECT_FACES = 24
"""Faces up to which a cell is projected into through every face and every pair's corner
(``project_into_cells``, K^3 / 2 numbers per target); a cell of more faces goes through
``project_into_large_cell`` (memory O(K + G))."""

TARGET_BATCH = 4
"""Targets projected together by ``project_into_large_cell``."""

FEASIBLE = 1e-9
"""Largest face excess (m) of a point still counted as in the cell (``project_into_cells``)."""

_BLOCK = 1 << 16
"""Points x faces checked at once by ``_largest_excess`` (8 bytes each)."""

_DEPTH = 1.0
"""How deep inside every face (m) the feasibility LP of ``_cell_point`` looks at most."""

_LIST_VERTICES = 32
"""Vertices up to which ``cell_ring`` clips in Python lists (faster than numpy there)."""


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
    K^2 / 2 corners of ``cell_corners`` (a polygon of more than ``_LIST_VERTICES`` vertices
    is clipped by one pass of numpy per face).

    Parameters
    ----------
    point : (2,) the square's centre (m)
    radius : its half-width (m), > 0
    normals : (K, 2) the cell's face normals, pointing out of the cell
    offsets : (K,) the faces' offsets (m)
    """
    clipped = _clip(point, radius, normals, offsets)
    return None if clipped is None else clipped[1]


def _clip(point, radius: float, normals: np.ndarray, offsets: np.ndarray):
    """``cell_ring``'s clip: (the polygon's vertices (V, 2), its edges' face tags) or None."""
    x, y = float(point[0]), float(point[1])
    poly = [(x - radius, y - radius), (x + radius, y - radius)]
    poly += [(x + radius, y + radius), (x - radius, y + radius)]
    tags = [-1, -1, -1, -1]  # the face each edge (vertex i to i + 1) lies on
    rows = list(zip(normals.tolist(), offsets.tolist(), strict=True))
    for f, ((nx, ny), o) in enumerate(rows):
        if len(poly) > _LIST_VERTICES:  # the rest with numpy, the same arithmetic
            return _clipped_arrays(poly, tags, rows, f)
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
    return np.array(poly), tags


def _clipped_arrays(poly, tags, rows, start: int):
    """``_clip`` of ``poly`` (vertices (x, y), the edges' ``tags``) by the faces
    ``rows[start:]`` ((normal, offset) each), one pass of numpy per face: the same
    arithmetic as the list loop, so the same bits."""
    px, py = np.array([a for a, _ in poly]), np.array([b for _, b in poly])
    tags = np.array(tags, dtype=np.int64)
    for f in range(start, len(rows)):
        (nx, ny), o = rows[f]
        side = nx * px + ny * py - o  # > 0: outside this face
        if side.max() <= 0.0:
            continue
        if side.min() > 0.0:
            return None
        n = px.size
        keep = side <= 0.0
        # the edges from vertex i to b = i + 1 that cross the face's line, and where
        cross = np.empty(n, dtype=bool)
        np.not_equal(keep[:-1], keep[1:], out=cross[:-1])
        cross[-1] = keep[-1] != keep[0]
        i = np.flatnonzero(cross)
        b = i + 1
        b[b == n] = 0
        sa = side[i]
        t = sa / (sa - side[b])
        ax, ay = px[i], py[i]
        # each vertex kept, then where its edge crosses (leaving: along the face from there)
        slots = np.empty((n, 2), dtype=bool)
        slots[:, 0], slots[:, 1] = keep, cross
        slots = slots.ravel()
        new_x, new_y, new_tags = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2), np.int64)
        new_x[:, 0], new_y[:, 0], new_tags[:, 0] = px, py, tags
        new_x[i, 1] = ax + t * (px[b] - ax)
        new_y[i, 1] = ay + t * (py[b] - ay)
        new_tags[i, 1] = np.where(keep[i], f, tags[i])
        px, py, tags = new_x.ravel()[slots], new_y.ravel()[slots], new_tags.ravel()[slots]
    return np.column_stack([px, py]), tags.tolist()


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


def project_into_cell(
    goal: np.ndarray, normals: np.ndarray, offsets: np.ndarray, inside: np.ndarray | None = None
) -> np.ndarray:
    """Closest point to ``goal`` (2,) in {p : normals @ p <= offsets}, normals (K, 2):
    ``project_into_cells`` of one goal for K <= ``DIRECT_FACES``, ``project_into_large_cell``
    for more; ``goal`` itself (a copy) when K = 0.

    Parameters
    ----------
    goal : (2,) the point to project (m)
    normals : (K, 2) the cell's face normals, pointing out of the cell
    offsets : (K,) the faces' offsets (m): the cell is normals @ p <= offsets
    inside : (2,) a point that may be in the cell (m), e.g. the robot's position, or None;
        used for K > ``DIRECT_FACES`` only (``project_into_large_cell``)
    """
    if normals.shape[0] == 0:
        return goal.copy()
    return project_into(goal[None], normals, offsets, inside)[0]


def project_into(
    targets: np.ndarray, normals: np.ndarray, offsets: np.ndarray, inside: np.ndarray | None = None
) -> np.ndarray:
    """Closest points (G, 2) to ``targets`` (G, 2) in the cell {p : normals @ p <= offsets},
    K >= 1 faces: through every face and every pair's corner (``project_into_cells``) up
    to ``DIRECT_FACES`` faces, through the faces near a point of the cell above
    (``project_into_large_cell``, the same answers in memory O(K + G)).

    Parameters
    ----------
    targets : (G, 2) the points to project (m)
    normals : (K, 2) the cell's face normals, pointing out of the cell
    offsets : (K,) the faces' offsets (m)
    inside : (2,) a point that may be in the cell (m), e.g. the robot's position, or None;
        used above ``DIRECT_FACES`` faces only
    """
    if normals.shape[0] > DIRECT_FACES:
        return project_into_large_cell(targets, normals, offsets, inside)
    return project_into_cells(targets, normals, offsets)


def project_into_large_cell(
    targets: np.ndarray,
    normals: np.ndarray,
    offsets: np.ndarray,
    inside: np.ndarray | None = None,
) -> np.ndarray:
    """Closest points (G, 2) to ``targets`` (G, 2) in the cell {p : normals @ p <= offsets}
    of any number K of faces, in memory O(K + G): the answers of ``project_into_cells``
    (whose K^3 / 2 numbers per target do not fit for hundreds of faces).

    Why it is exact. Take any point c of the cell (below). The cell's point p* nearest a
    target t is no farther from t than c is, so |p* - c| <= |p* - t| + |t - c| <= 2 |t - c|
    <= 2 R, with R = max |t - c| over the targets: p* lies in the square S of half-width
    2 R around c. ``cell_ring`` clips S by each face; the faces left on the polygon's edges
    (the ring) make a cell C' that holds the cell and equals it within S. The point of C'
    nearest t is no farther from t than p* is, so it lies in S too, hence in the cell: it
    is p*. It is found as ``project_into_cells`` finds it, among t, its projections on the
    ring's face lines and the corners of consecutive ring faces (C''s vertices in S), each
    checked against the ring's faces, but in blocks: O(K) memory per batch of
    ``TARGET_BATCH`` targets, O(K'^2) time per target for K' ring faces (plus the clip,
    O(K V) for the polygon's V vertices).

    The point c. ``inside`` where it is in the cell (normals @ inside <= offsets, exactly);
    else the mean of the cell's vertices near ``inside`` where that is in the cell
    (``_cell_point``); else the point of a small LP (``scipy.optimize.linprog``, HiGHS)
    on (p, s): minimise s subject to normals @ p - s <= offsets and s >= -1 m, the cell's
    most interior point (its largest inscribed circle's centre, or a point 1 m inside every
    face). The LP's point counts as in the cell where its largest face excess is at most
    ``FEASIBLE``, the tolerance of ``project_into_cells`` (HiGHS's own, 1e-7, matters only
    for cells less than about 1e-7 m wide).

    An empty cell (the LP's point is more than ``FEASIBLE`` outside some face): every
    target gets the LP's point, which minimises the largest face excess (to HiGHS's
    tolerance), so the answer does not depend on the target. If the LP fails (it is always
    feasible and bounded, so only numerically), every target gets ``inside`` (or the
    targets' mean where ``inside`` is None). If, by rounding, no candidate of a target is
    feasible, it gets c, and so does every target where 2 R overflows. A non-finite target
    is answered with itself (it has no nearest point). Where the cell is empty,
    ``project_into_cells`` answers each target with its least-violating candidate instead.

    Parameters
    ----------
    targets : (G, 2) the points to project (m)
    normals : (K, 2) the cell's face normals (unit length: the excesses are in metres),
        pointing out of the cell
    offsets : (K,) the faces' offsets (m): the cell is normals @ p <= offsets
    inside : (2,) a point that may be in the cell (m), e.g. the robot's position, or None;
        it saves the LP where it is in the cell

    Returns
    -------
    (G, 2) the cell's points nearest ``targets`` (m), a new array
    """
    targets = np.asarray(targets, dtype=float).reshape(-1, 2)
    G = targets.shape[0]
    if normals.shape[0] == 0 or G == 0:
        return targets.copy()
    finite = np.isfinite(targets).all(axis=1)
    if not finite.all():  # a non-finite target is answered with itself
        out = targets.copy()
        if finite.any():
            out[finite] = project_into_large_cell(targets[finite], normals, offsets, inside)
        return out
    centre, feasible = _cell_point(normals, offsets, targets, inside)
    if not feasible:
        return np.tile(centre, (G, 1))
    gap = targets - centre
    reach = float(np.max(np.hypot(gap[:, 0], gap[:, 1])))
    if reach == 0.0:  # every target at c, which is in the cell
        return targets.copy()
    if not np.isfinite(2.0 * reach):  # coordinates near 1e308 m: no square to clip
        return np.tile(centre, (G, 1))
    ring = cell_ring(centre, 2.0 * reach, normals, offsets)
    if ring is None:  # c within FEASIBLE of the cell and every target within ~1e-9 of it
        return np.tile(centre, (G, 1))
    used = sorted({f for f in ring if f >= 0})
    if not used:  # no face bounds the cell within 2 R of c: every target is in it
        return targets.copy()
    local = {f: k for k, f in enumerate(used)}
    after = [*ring[1:], ring[0]]
    pairs = [(local[a], local[b]) for a, b in zip(ring, after, strict=True) if a >= 0 and b >= 0]
    normals, offsets = normals[used], offsets[used]
    i, j = np.array(pairs, dtype=np.int64).reshape(-1, 2).T
    corners = cell_corners(normals, offsets, (i, j))
    corners = corners[_largest_excess(corners, normals, offsets) <= FEASIBLE]  # once per cell
    return np.concatenate(
        [
            _nearest_candidates(targets[b : b + TARGET_BATCH], normals, offsets, corners, centre)
            for b in range(0, G, TARGET_BATCH)
        ]
    )


def _cell_point(normals, offsets, targets, inside) -> tuple[np.ndarray, bool]:
    """A point (2,) of the cell for ``project_into_large_cell`` and whether it is in the
    cell (to ``FEASIBLE``): ``inside`` if it is in it; else the mean of the vertices of the
    cell within the square of half-width 2 max |t - inside| around ``inside`` (``_clip``;
    ``inside`` the targets' mean where None), if that mean is in the cell; else the LP's
    point; where the LP fails, ``inside`` (or the targets' mean) and False.

    The vertices' mean is a convex combination of points of the (convex) cell, so in it
    up to rounding, which the exact test settles. It serves a robot a little outside its
    cell (noise, or a BVC robot on its face by rounding) without the LP and without
    importing ``scipy.optimize`` in the control loop.
    """
    if inside is not None:
        inside = np.asarray(inside, dtype=float)
        if np.all(normals @ inside <= offsets):
            return inside, True
        reference = inside
    else:
        reference = targets.mean(axis=0)
    gap = targets - reference
    radius = 2.0 * float(np.max(np.hypot(gap[:, 0], gap[:, 1])))
    if radius > 0.0 and np.isfinite(radius):
        clipped = _clip(reference, radius, normals, offsets)
        if clipped is not None:
            point = clipped[0].mean(axis=0)
            if np.all(normals @ point <= offsets):
                return point, True
    from scipy.optimize import linprog  # slow to import, and this path is rare

    # in coordinates centred on the reference: a free p is then 0 there, not at the origin
    K = normals.shape[0]
    result = linprog(
        np.array([0.0, 0.0, 1.0]),
        A_ub=np.column_stack([normals, -np.ones(K)]),
        b_ub=offsets - normals @ reference,
        bounds=[(None, None), (None, None), (-_DEPTH, None)],
        method="highs",
    )
    if result.status != 0 or result.x is None:
        return reference, False
    point = reference + result.x[:2]
    return point, bool(np.max(normals @ point - offsets) <= FEASIBLE)


def _largest_excess(points: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """max_k (normals_k @ p - offsets_k) (M,) of each of ``points`` (M, 2) (m), ``_BLOCK``
    points x faces at a time."""
    K = normals.shape[0]
    rows = max(1, _BLOCK // K)
    out = np.empty(points.shape[0])
    nx, ny = normals[:, 0], normals[:, 1]
    for b in range(0, points.shape[0], rows):
        x, y = points[b : b + rows, 0:1], points[b : b + rows, 1:2]
        out[b : b + rows] = (x * nx + y * ny - offsets).max(axis=1)
    return out


def _candidates(
    goals: np.ndarray, normals: np.ndarray, offsets: np.ndarray, corners: np.ndarray
) -> np.ndarray:
    """The points (G, 1 + K + P, 2) a goal's nearest point of the cell is among: per goal
    of ``goals`` (G, 2), the goal itself, its feet on the K face lines (``normals`` (K, 2),
    ``offsets`` (K,)) and the P ``corners`` (P, 2), in that order (m)."""
    K = normals.shape[0]
    along = (normals[None] @ goals[:, :, None])[..., 0]  # normals @ goal, (G, K)
    points = np.empty((goals.shape[0], 1 + K + corners.shape[0], 2))
    points[:, 0] = goals
    points[:, 1 : 1 + K] = goals[:, None] - (along - offsets)[:, :, None] * normals
    points[:, 1 + K :] = corners
    return points


def _nearest_feasible(goals: np.ndarray, points: np.ndarray, feasible: np.ndarray):
    """Per goal of ``goals`` (G, 2): the index of its nearest feasible candidate among
    ``points`` (G, C, 2) (``feasible`` (G, C)), the first of equals, and the distances
    (G, C) (m), inf where infeasible (all inf: index 0)."""
    away = points - goals[:, None]
    # np.linalg.norm(away, axis=2), without its dispatch; infeasible points never nearest
    distance = np.where(feasible, np.sqrt(np.add.reduce(away * away, axis=2)), np.inf)
    return distance.argmin(axis=1), distance


def _nearest_candidates(goals, normals, offsets, corners, fallback) -> np.ndarray:
    """``project_into_cells`` of ``goals`` (G, 2) with the vertex candidates ``corners``
    (P, 2) already known to be feasible, the faces checked in blocks (``_largest_excess``);
    ``fallback`` (2,) for a goal none of whose candidates is feasible."""
    G, K = goals.shape[0], normals.shape[0]
    points = _candidates(goals, normals, offsets, corners)
    feasible = np.ones(points.shape[:2], dtype=bool)
    # the goals and their feet; the corners are feasible
    excess = _largest_excess(points[:, : 1 + K].reshape(-1, 2), normals, offsets)
    feasible[:, : 1 + K] = (excess <= FEASIBLE).reshape(G, 1 + K)
    pick, distance = _nearest_feasible(goals, points, feasible)
    rows = np.arange(G)
    out = points[rows, pick]
    out[~np.isfinite(distance[rows, pick])] = fallback
    return out


def project_into_cells(goals: np.ndarray, normals: np.ndarray, offsets: np.ndarray) -> np.ndarray:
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
    """
    points = _candidates(goals, normals, offsets, cell_corners(normals, offsets))
    excess = (points @ normals.T - offsets).max(axis=2)
    feasible = excess <= FEASIBLE
    nearest, _ = _nearest_feasible(goals, points, feasible)
    pick = np.where(feasible.any(axis=1), nearest, excess.argmin(axis=1))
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
        radius2 = self.config.avoidance.communication_radius_squared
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
        k = self._step_index(k)
        obstacles, messages = self._received(obstacles, messages)
        dt, v_max = self.config.mpc.dt, self.config.mpc.v_max
        p, g = state[:2], self.goal[:2]
        normals, offsets = self.cell(state, obstacles, messages)
        t_solve = time.perf_counter()
        target = project_into_cell(g, normals, offsets, p)
        to_goal = g - p
        far = np.hypot(*to_goal) > self.config.robot.radius
        if far and np.hypot(*(target - p)) < 0.05 * v_max * dt:
            self._stuck += 1
        else:
            self._stuck = 0
        if self._stuck >= self.stuck_steps and normals.shape[0]:
            # right-hand rule: along the blocking face, to the right of the goal direction
            right = np.array([to_goal[1], -to_goal[0]]) / np.hypot(*to_goal)
            target = project_into_cell(p + v_max * dt * right, normals, offsets, p)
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

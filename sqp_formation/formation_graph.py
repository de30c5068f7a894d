"""Formation graphs: templates, Delaunay edges and goal slots (thesis §3.1–3.2, §4.7).

A formation is F = (G, D_F): an undirected graph G = (V, E) over the robots and a desired
distance d̄_ij for every edge (i, j) in E; the formation cost (eq. 4.14) pulls each pair of
neighbours towards its d̄_ij. This module builds such graphs:

- ``template_points`` lays out a shape (line abreast, regular polygon, grid, circle)
  centred on its centroid;
- ``delaunay_graph`` connects the template's points by the edges of its Delaunay
  triangulation (§3.2) and takes the template distances as d̄_ij. Where there is no
  triangulation (one or two robots, all points on a line) it falls back to a path graph
  along the points' principal axis and says so (``FormationGraph.degenerate``);
- ``current_position_graph`` is the thesis's variant: the Delaunay graph of where the
  robots are now, with the current distances as d̄_ij;
- ``graph_from_edges`` takes explicit edges and distances, e.g. from a scenario file;
- ``assign_slots``, ``place_formation`` and ``best_placement`` decide which robot flies to
  which template point at the goal, minimising the total squared travel distance.

Robots are numbered 0..M-1 in the order of the points; every edge is stored once, as
(i, j) with i < j, and the edges are sorted lexicographically.
"""

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from sqp_formation.errors import ConfigError, DimensionError
from sqp_formation.validation import choice, finite_number, integer, positive

if TYPE_CHECKING:
    from scipy.spatial import Voronoi

# scipy.optimize and scipy.spatial are imported where they are used: together they are
# about a third of the package's import time, and most processes (a robot's agent, a run
# without a formation) never build a graph or an assignment.

SHAPES = ("line", "triangle", "square", "pentagon", "hexagon", "grid", "circle")
POLYGON_VERTICES = {"triangle": 3, "square": 4, "pentagon": 5, "hexagon": 6}

COLLINEAR_TOLERANCE = 1e-9
"""Points whose second principal extent is at most this fraction of the first are a line;
points closer than this fraction of the spread coincide."""


def _is_index(value) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def _points(field: str, value: ArrayLike) -> np.ndarray:
    """Return ``value`` as a new (M, 2) float array with M >= 1 finite rows."""
    try:
        out = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise DimensionError(
            f"{field}: expected an (M, 2) array of finite numbers, got {value!r}"
        ) from None
    if out.ndim != 2 or out.shape[1] != 2 or out.shape[0] < 1:
        raise DimensionError(f"{field}: expected an (M, 2) array with M >= 1, got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise DimensionError(f"{field}: expected finite numbers, got {out.tolist()}")
    return out


def _point(field: str, value: ArrayLike) -> np.ndarray:
    """Return ``value`` as a new (2,) finite float array."""
    try:
        out = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise DimensionError(f"{field}: expected 2 finite numbers, got {value!r}") from None
    if out.shape != (2,) or not np.all(np.isfinite(out)):
        raise DimensionError(f"{field}: expected 2 finite numbers, got {value!r}")
    return out


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array)
    array.setflags(write=False)
    return array


# ---------------------------------------------------------------------------------------
# Templates
# ---------------------------------------------------------------------------------------


def _ring(count: int, radius: float) -> np.ndarray:
    """``count`` points evenly on a circle of ``radius``, the first on the +x axis."""
    angles = 2.0 * np.pi * np.arange(count) / count
    return radius * np.column_stack((np.cos(angles), np.sin(angles)))


def template_points(shape: str, robots: int, scale: float) -> np.ndarray:
    """Points of a formation template, centred on their centroid.

    Parameters
    ----------
    shape : one of ``SHAPES``

        - ``"triangle"``, ``"square"``, ``"pentagon"``, ``"hexagon"``: the regular polygon
          with edge length ``scale``, first vertex on the +x axis; ``robots`` must equal
          its vertex count (3, 4, 5, 6);
        - ``"line"``: a line abreast, perpendicular to travel along +x: points spaced
          ``scale`` along y, in increasing y;
        - ``"grid"``: ceil(sqrt(M)) columns spaced ``scale`` along y, filled row by row;
          each further row lies ``scale`` behind (towards -x) the previous one, so the
          last row may be partial (M = 5 gives a row of 3 and a row of 2);
        - ``"circle"``: M points evenly on a circle, adjacent points ``scale`` apart
          (chord length), the first on the +x axis.
    robots : number of robots M (>= 1)
    scale : edge length, spacing or chord (m), > 0

    Returns
    -------
    (M, 2) template positions (m); their mean is the origin.

    Raises
    ------
    ConfigError
        ``formation.shape`` for an unknown shape or a polygon with the wrong number of
        robots, ``robots`` for M < 1, ``formation.scale`` for a scale that is not a
        positive finite number.
    """
    choice("formation.shape", shape, SHAPES)
    robots = integer("robots", robots, minimum=1)
    scale = positive("formation.scale", scale)
    if shape in POLYGON_VERTICES:
        n = POLYGON_VERTICES[shape]
        if robots != n:
            raise ConfigError(
                "formation.shape", f"a {shape} needs exactly {n} robots, got {robots}"
            )
        points = _ring(n, scale / (2.0 * math.sin(math.pi / n)))
    elif shape == "line":
        points = np.column_stack((np.zeros(robots), scale * np.arange(robots)))
    elif shape == "grid":
        columns = math.ceil(math.sqrt(robots))
        k = np.arange(robots)
        points = scale * np.column_stack((-(k // columns), k % columns)).astype(float)
    elif robots == 1:  # circle of one
        points = np.zeros((1, 2))
    else:  # circle
        points = _ring(robots, scale / (2.0 * math.sin(math.pi / robots)))
    return points - points.mean(axis=0)


# ---------------------------------------------------------------------------------------
# Graphs
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FormationGraph:
    """Formation F = (G, D_F): undirected edges and their desired distances (thesis §3.1).

    The arrays are read-only copies. Graphs compare by identity (``eq=False``).

    Attributes
    ----------
    edges : (E, 2) int robot pairs (i, j), i < j, unique, sorted lexicographically
    lengths : (E,) desired distances d̄_ij (m), > 0
    points : (M, 2) template (or robot positions) the graph was built from (m), or None
        for a graph given by explicit edges (``graph_from_edges``)
    degenerate : True when there was no triangulation (one or two robots, or all points
        on a line) and the edges are a path along the points' principal axis
    robots : number of robots M; defaults to ``len(points)``

    Raises
    ------
    DimensionError
        An array has the wrong shape or the edges/lengths break the invariants above.
    """

    edges: np.ndarray
    lengths: np.ndarray
    points: np.ndarray | None
    degenerate: bool = False
    robots: int | None = None

    def __post_init__(self):
        edges = np.asarray(self.edges)
        if edges.size == 0:
            edges = np.empty((0, 2), dtype=np.intp)
        if edges.ndim != 2 or edges.shape[1] != 2 or edges.dtype.kind not in "iu":
            raise DimensionError(f"edges: expected an (E, 2) integer array, got {self.edges!r}")
        edges = edges.astype(np.intp)
        lengths = np.asarray(self.lengths, dtype=float)
        points = None if self.points is None else _points("points", self.points)
        if self.robots is None:
            if points is None:
                raise DimensionError("robots: needed when points is None")
            robots = len(points)
        else:
            robots = integer("robots", self.robots, minimum=1)
            if points is not None and len(points) != robots:
                raise DimensionError(f"points: expected {robots} rows, got {len(points)}")
        if lengths.shape != (len(edges),):
            raise DimensionError(f"lengths: expected shape ({len(edges)},), got {lengths.shape}")
        if len(edges):
            if edges.min() < 0 or edges.max() >= robots:
                raise DimensionError(f"edges: robot indices must be in [0, {robots})")
            if np.any(edges[:, 0] >= edges[:, 1]):
                raise DimensionError("edges: every pair (i, j) needs i < j")
            keys = edges[:, 0] * robots + edges[:, 1]
            if np.any(np.diff(keys) <= 0):
                raise DimensionError("edges: must be unique and sorted lexicographically")
        if not np.all(np.isfinite(lengths) & (lengths > 0.0)):
            raise DimensionError(f"lengths: must be positive and finite, got {lengths.tolist()}")
        if not isinstance(self.degenerate, bool):
            raise DimensionError(f"degenerate: expected true or false, got {self.degenerate!r}")
        object.__setattr__(self, "edges", _frozen(edges))
        object.__setattr__(self, "lengths", _frozen(lengths))
        object.__setattr__(self, "points", None if points is None else _frozen(points))
        object.__setattr__(self, "robots", robots)

    def neighbours(self, i: int) -> dict[int, float]:
        """Neighbours of robot ``i``: neighbour index -> desired distance d̄_ij (m).

        Sorted by neighbour index; empty for a robot without edges.
        """
        if not _is_index(i) or not 0 <= i < self.robots:
            raise ConfigError("robot", f"must be an index in [0, {self.robots}), got {i!r}")
        out = {}
        for (a, b), d in zip(self.edges.tolist(), self.lengths.tolist(), strict=True):
            if a == i:
                out[b] = d
            elif b == i:
                out[a] = d
        return dict(sorted(out.items()))


def _edge_lengths(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points[edges[:, 1]] - points[edges[:, 0]], axis=1)


def _principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Singular values (2,) and principal directions (2, 2 rows) of the centred points."""
    _, s, vt = np.linalg.svd(points - points.mean(axis=0), full_matrices=True)
    return np.pad(s, (0, 2 - s.size)), vt


def _collinear(points: np.ndarray) -> bool:
    s, _ = _principal_axes(points)
    return bool(s[1] <= COLLINEAR_TOLERANCE * s[0])


def _check_distinct(field: str, points: np.ndarray) -> None:
    if len(points) < 2:
        return
    spread = float(np.max(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    from scipy.spatial.distance import pdist

    gaps = pdist(points)  # condensed: pairs in np.triu_indices order
    k = int(np.argmin(gaps))
    if gaps[k] <= COLLINEAR_TOLERANCE * spread:
        i, j = (int(v[k]) for v in np.triu_indices(len(points), 1))
        raise ConfigError(field, f"points {i} and {j} coincide at {points[i].tolist()}")


def _path_graph(points: np.ndarray) -> FormationGraph:
    """Consecutive points along the principal axis, for point sets with no triangulation."""
    if len(points) == 1:
        edges = np.empty((0, 2), dtype=np.intp)
    else:
        _, vt = _principal_axes(points)
        order = np.argsort((points - points.mean(axis=0)) @ vt[0], kind="stable")
        edges = np.sort(np.column_stack((order[:-1], order[1:])), axis=1)
        edges = edges[np.lexsort((edges[:, 1], edges[:, 0]))]
    return FormationGraph(edges, _edge_lengths(points, edges), points, degenerate=True)


def _delaunay(field: str, points: ArrayLike) -> FormationGraph:
    points = _points(field, points)
    _check_distinct(field, points)
    if len(points) < 3 or _collinear(points):
        return _path_graph(points)
    from scipy.spatial import Delaunay, QhullError

    try:
        tri = Delaunay(points)
    except QhullError:  # nearly collinear beyond what the rank test caught
        return _path_graph(points)
    if len(tri.coplanar):
        dropped = sorted(set(tri.coplanar[:, 0].tolist()))
        raise ConfigError(field, f"points {dropped} nearly coincide with others")
    simplices = tri.simplices
    a, b, c = (points[simplices[:, k]] for k in range(3))
    cross = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    s, _ = _principal_axes(points)
    simplices = simplices[np.abs(cross) > COLLINEAR_TOLERANCE * s[0] ** 2]  # flat triangles
    pairs = np.concatenate([simplices[:, [0, 1]], simplices[:, [1, 2]], simplices[:, [0, 2]]])
    edges = np.unique(np.sort(pairs, axis=1), axis=0)  # unique rows, lexicographic
    return FormationGraph(edges, _edge_lengths(points, edges), points)


def delaunay_graph(points: ArrayLike) -> FormationGraph:
    """Formation graph from the Delaunay triangulation of a template (thesis §3.2).

    The edges are the sides of the Delaunay triangles; each desired distance d̄_ij is the
    template distance between points i and j. For co-circular points (regular polygons,
    square grid cells) the triangulation is not unique and any valid one is returned: a
    convex polygon of n vertices always gets its n sides and n - 3 diagonals.

    Degenerate templates get a path graph instead, connecting the points in order along
    their principal axis, and ``degenerate=True``: one point (no edges), two points (one
    edge), all points on a line (second principal extent at most ``COLLINEAR_TOLERANCE``
    times the first) or a triangulation qhull rejects.

    Parameters
    ----------
    points : (M, 2) template positions (m), M >= 1, pairwise distinct

    Returns
    -------
    FormationGraph with ``points`` a copy of the template.

    Raises
    ------
    DimensionError
        ``points`` is not an (M, 2) array of finite numbers.
    ConfigError
        ``points``: two points coincide.
    """
    return _delaunay("points", points)


def current_position_graph(positions: ArrayLike) -> FormationGraph:
    """The thesis's variant: the Delaunay graph of the robots' current positions.

    Same as ``delaunay_graph`` with the current distances as desired distances, so the
    formation holds whatever shape the robots are in now.

    Parameters
    ----------
    positions : (M, 2) current robot positions (m), pairwise distinct

    Raises
    ------
    DimensionError, ConfigError
        As ``delaunay_graph``, naming ``positions``.
    """
    return _delaunay("positions", positions)


def graph_from_edges(edges, lengths, robots: int) -> FormationGraph:
    """Formation graph from explicit edges and desired distances (e.g. a scenario file).

    Parameters
    ----------
    edges : (E, 2) pairs of robot indices [i, j]; either order, stored as i < j
    lengths : (E,) desired distances d̄_ij (m), one per edge, positive and finite
    robots : number of robots M (>= 1); indices are 0..M-1

    Returns
    -------
    FormationGraph with ``points=None``, edges sorted and ``lengths`` permuted with them.
    Robots without edges and disconnected graphs are allowed.

    Raises
    ------
    ConfigError
        ``robots`` for M < 1; ``formation.edges`` when it is not a list of pairs;
        ``formation.edges[k]`` for a pair that is not two integers, an index of a robot
        that does not exist, a self-loop or a duplicate of an earlier edge;
        ``formation.lengths`` for a count that does not match the edges;
        ``formation.lengths[k]`` for a length that is not a positive finite number.
    """
    robots = integer("robots", robots, minimum=1)
    if isinstance(edges, str | bytes) or not hasattr(edges, "__iter__"):
        raise ConfigError("formation.edges", f"expected a list of [i, j] pairs, got {edges!r}")
    if isinstance(lengths, str | bytes) or not hasattr(lengths, "__iter__"):
        raise ConfigError("formation.lengths", f"expected a list of numbers, got {lengths!r}")
    edges, lengths = list(edges), list(lengths)
    pairs: list[tuple[int, int]] = []
    seen: dict[tuple[int, int], int] = {}
    for k, edge in enumerate(edges):
        field = f"formation.edges[{k}]"
        edge = list(edge) if hasattr(edge, "__iter__") and not isinstance(edge, str) else edge
        if not isinstance(edge, list) or len(edge) != 2 or not all(map(_is_index, edge)):
            raise ConfigError(field, f"expected a pair of robot indices [i, j], got {edge!r}")
        i, j = int(edge[0]), int(edge[1])
        for end in (i, j):
            if not 0 <= end < robots:
                raise ConfigError(field, f"robot {end} does not exist (robots are 0..{robots - 1})")
        if i == j:
            raise ConfigError(field, f"self-loop: both ends are robot {i}")
        key = (min(i, j), max(i, j))
        if key in seen:
            raise ConfigError(field, f"duplicate of formation.edges[{seen[key]}], edge {list(key)}")
        seen[key] = k
        pairs.append(key)
    if len(lengths) != len(pairs):
        raise ConfigError(
            "formation.lengths",
            f"expected {len(pairs)} lengths (one per edge), got {len(lengths)}",
        )
    values = [positive(f"formation.lengths[{k}]", d) for k, d in enumerate(lengths)]
    edge_array = np.array(pairs, dtype=np.intp).reshape(-1, 2)
    order = np.lexsort((edge_array[:, 1], edge_array[:, 0]))
    return FormationGraph(
        edge_array[order], np.array(values, dtype=float)[order], None, robots=robots
    )


def voronoi(points: ArrayLike) -> "Voronoi | None":
    """Voronoi diagram of the points, for plotting (thesis Fig. 3.4, 5.6).

    Parameters
    ----------
    points : (M, 2) positions (m)

    Returns
    -------
    ``scipy.spatial.Voronoi``, or None for fewer than 3 points, collinear points or
    points qhull rejects.
    """
    points = _points("points", points)
    if len(points) < 3 or _collinear(points):
        return None
    from scipy.spatial import QhullError, Voronoi

    try:
        return Voronoi(points)
    except QhullError:
        return None


# ---------------------------------------------------------------------------------------
# Goal slots
# ---------------------------------------------------------------------------------------


def _assignment_cost(positions: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, float]:
    from scipy.optimize import linear_sum_assignment

    cost = np.sum((positions[:, None, :] - slots[None, :, :]) ** 2, axis=2)
    rows, cols = linear_sum_assignment(cost)
    assignment = np.empty(len(positions), dtype=np.intp)
    assignment[rows] = cols
    return assignment, float(cost[rows, cols].sum())


def _check_slot_count(positions: np.ndarray, slots: np.ndarray) -> None:
    if len(slots) < len(positions):
        raise ConfigError(
            "formation",
            f"fewer template points ({len(slots)}) than robots ({len(positions)})",
        )


def assign_slots(positions: ArrayLike, slots: ArrayLike) -> np.ndarray:
    """Which slot each robot flies to, minimising the total squared travel distance.

    Solved exactly by ``scipy.optimize.linear_sum_assignment`` (Hungarian method).

    Parameters
    ----------
    positions : (M, 2) robot positions (m)
    slots : (K, 2) goal slots (m), K >= M; with K > M the robots take the best M slots

    Returns
    -------
    (M,) int: ``assignment[i]`` is the slot index of robot i; all distinct.

    Raises
    ------
    DimensionError
        An argument is not an (n, 2) array of finite numbers.
    ConfigError
        ``formation``: fewer slots than robots.
    """
    positions = _points("positions", positions)
    slots = _points("slots", slots)
    _check_slot_count(positions, slots)
    return _assignment_cost(positions, slots)[0]


def _rotation(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def place_formation(template: ArrayLike, centroid: ArrayLike, orientation: float) -> np.ndarray:
    """Template rotated by ``orientation`` about the origin, then moved to ``centroid``.

    Parameters
    ----------
    template : (M, 2) template points (m), centred on the origin (``template_points``)
    centroid : (2,) where the template's origin goes (m)
    orientation : rotation (rad), counter-clockwise; 0 keeps the template's +x along +x

    Returns
    -------
    (M, 2) placed points (m).
    """
    template = _points("template", template)
    centroid = _point("centroid", centroid)
    orientation = finite_number("orientation", orientation)
    return template @ _rotation(orientation).T + centroid


def best_placement(
    positions: ArrayLike,
    template: ArrayLike,
    centroid: ArrayLike,
    orientations: int = 12,
    free_orientation: bool = True,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Orientation and slot assignment of the formation at its goal with least travel.

    For each candidate orientation 2 pi k / ``orientations`` (k = 0..orientations-1; only
    0 when ``free_orientation`` is False) the template is placed at ``centroid``
    (``place_formation``) and the robots optimally assigned (``assign_slots``); the
    candidate with the least total squared travel distance wins, the first one on ties, so
    a free orientation never costs more than orientation 0.

    Parameters
    ----------
    positions : (M, 2) robot positions (m)
    template : (K, 2) template points (m), K >= M, centred on the origin
    centroid : (2,) goal of the formation's centroid (m)
    orientations : number of candidate orientations (>= 1)
    free_orientation : try all candidates (True) or keep orientation 0 (False)

    Returns
    -------
    assignment : (M,) int slot index of each robot
    orientation : chosen orientation (rad), in [0, 2 pi)
    goals : (M, 2) goal position of each robot (m): ``goals[i]`` is its slot, placed

    Raises
    ------
    DimensionError
        An array has the wrong shape or non-finite values.
    ConfigError
        ``formation``: fewer template points than robots; ``orientations`` < 1;
        ``free_orientation`` not a bool.
    """
    positions = _points("positions", positions)
    template = _points("template", template)
    _check_slot_count(positions, template)
    count = integer("orientations", orientations, minimum=1)
    if not isinstance(free_orientation, bool):
        raise ConfigError("free_orientation", f"expected true or false, got {free_orientation!r}")
    angles = 2.0 * np.pi * np.arange(count) / count if free_orientation else np.zeros(1)
    best = None
    for angle in angles.tolist():
        placed = place_formation(template, centroid, angle)
        assignment, cost = _assignment_cost(positions, placed)
        if best is None or cost < best[0]:
            best = (cost, assignment, angle, placed[assignment])
    _, assignment, angle, goals = best
    return assignment, angle, goals

"""Formations in scenarios: the ``[formation]`` table, events, and planning slot goals.

A scenario's formation::

    [formation]
    shape = "triangle"        # line, triangle, square, pentagon, hexagon, grid, circle
    scale = 2.0               # edge length (m)
    # points = [[0, 0], [2, 0], [1, 1.7]]    # or an explicit template (m)
    # edges = [[0, 1], [1, 2]]               # or explicit edges ...
    # lengths = [2.0, 2.0]                   # ... with desired distances (m)
    goal = [6.0, 0.0]         # formation goal: centroid (m); robots then need no goal
    orientation = 0.0         # formation orientation at the goal (rad), or "free"
    assignment = "hungarian"  # robots to slots minimising squared travel, or "fixed"
    graph = "template"        # Delaunay of the template, or "current" (thesis: of the
                              # robots' positions when the formation is set up)

    [[events]]                # optional, in time order
    time = 8.0                # (s)
    kind = "reshape"          # a new shape (and scale): re-assign, re-triangulate
    shape = "hexagon"
    scale = 1.2

    [[events]]
    time = 6.0
    kind = "remove"           # robot leaves (stops sharing); the rest close up
    robot = 2
"""

from dataclasses import dataclass

import numpy as np

from sqp_formation.errors import ConfigError
from sqp_formation.formation_graph import (
    SHAPES,
    assign_slots,
    best_placement,
    current_position_graph,
    delaunay_graph,
    graph_from_edges,
    place_formation,
    template_points,
)
from sqp_formation.validation import choice, finite_number, integer, positive, vector

_KEYS = {
    "shape",
    "scale",
    "points",
    "edges",
    "lengths",
    "goal",
    "orientation",
    "assignment",
    "graph",
}
_POLYGONS = {"triangle": 3, "square": 4, "pentagon": 5, "hexagon": 6}


@dataclass(frozen=True)
class FormationSpec:
    """What shape the robots hold and where it goes (see the module docstring)."""

    shape: str | None = None
    scale: float = 1.0
    points: tuple | None = None
    edges: tuple | None = None
    lengths: tuple | None = None
    goal: tuple[float, float] | None = None
    orientation: float | None = 0.0  # None: free (chosen with the assignment)
    assignment: str = "hungarian"
    graph: str = "template"


@dataclass(frozen=True)
class FormationEvent:
    """A change at ``time`` (s): ``reshape`` to ``shape``/``scale``, or ``remove`` a robot."""

    time: float
    kind: str
    shape: str | None = None
    scale: float | None = None
    robot: int | None = None


@dataclass(frozen=True)
class FormationPlan:
    """Goals and graph for the active robots.

    Attributes
    ----------
    robots : (M',) ids of the robots in the formation
    goals : (M', 2) slot goal positions (m), or None where robots keep their own goals
    edges : (E, 2) pairs of robot ids; lengths : (E,) desired distances (m)
    """

    robots: np.ndarray
    goals: np.ndarray | None
    edges: np.ndarray
    lengths: np.ndarray


def parse_formation(table, robots: int) -> FormationSpec:
    """Validate a ``[formation]`` table."""
    if not isinstance(table, dict):
        raise ConfigError("formation", f"expected a table, got {table!r}")
    for key in table:
        if key not in _KEYS:
            raise ConfigError(
                f"formation.{key}", f"unknown key (known: {', '.join(sorted(_KEYS))})"
            )
    shape = table.get("shape")
    points = table.get("points")
    edges = table.get("edges")
    if sum(x is not None for x in (shape, points, edges)) != 1:
        raise ConfigError("formation", "give exactly one of shape, points or edges")
    scale = 1.0
    if shape is not None:
        choice("formation.shape", shape, SHAPES)
        scale = positive("formation.scale", table.get("scale", 1.0))
        template_points(shape, robots, scale)  # checks the robot count
    if points is not None:
        if not isinstance(points, list) or len(points) < robots:
            n = len(points) if isinstance(points, list) else 0
            raise ConfigError(
                "formation.points", f"fewer template points ({n}) than robots ({robots})"
            )
        points = tuple(vector(f"formation.points[{i}]", p, 2) for i, p in enumerate(points))
    lengths = None
    if edges is not None:
        lengths = table.get("lengths")
        if lengths is None:
            raise ConfigError("formation.lengths", "missing (one desired distance per edge)")
        graph_from_edges(edges, lengths, robots)  # validates
        edges = tuple(tuple(e) for e in edges)
        lengths = tuple(float(v) for v in lengths)
    goal = table.get("goal")
    if goal is not None:
        goal = vector("formation.goal", goal, 2)
    orientation = table.get("orientation", 0.0)
    orientation = (
        None if orientation == "free" else finite_number("formation.orientation", orientation)
    )
    return FormationSpec(
        shape=shape,
        scale=scale,
        points=points,
        edges=edges,
        lengths=lengths,
        goal=goal,
        orientation=orientation,
        assignment=choice(
            "formation.assignment", table.get("assignment", "hungarian"), ("hungarian", "fixed")
        ),
        graph=choice("formation.graph", table.get("graph", "template"), ("template", "current")),
    )


def parse_events(entries, robots: int) -> tuple[FormationEvent, ...]:
    """Validate ``[[events]]``."""
    if not isinstance(entries, list):
        raise ConfigError("events", "expected a list of [[events]] tables")
    out = []
    removed: set[int] = set()
    for i, e in enumerate(entries):
        where = f"events[{i}]"
        if not isinstance(e, dict):
            raise ConfigError(where, "expected a table")
        for key in e:
            if key not in {"time", "kind", "shape", "scale", "robot"}:
                raise ConfigError(f"{where}.{key}", "unknown key")
        time = positive(f"{where}.time", e.get("time", -1.0), allow_zero=True)
        kind = choice(f"{where}.kind", e.get("kind"), ("reshape", "remove"))
        if kind == "reshape":
            shape = choice(f"{where}.shape", e.get("shape"), SHAPES)
            scale = positive(f"{where}.scale", e.get("scale", 1.0))
            out.append(FormationEvent(time, kind, shape=shape, scale=scale))
        else:
            robot = integer(f"{where}.robot", e.get("robot"), minimum=0)
            if robot >= robots:
                raise ConfigError(f"{where}.robot", f"no robot {robot} (robots 0..{robots - 1})")
            if robot in removed:
                raise ConfigError(f"{where}.robot", f"robot {robot} is removed already")
            removed.add(robot)
            if len(removed) == robots:
                raise ConfigError(f"{where}.robot", "would remove the last robot")
            out.append(FormationEvent(time, kind, robot=robot))
    times = [e.time for e in out]
    if times != sorted(times):
        raise ConfigError("events", "must be in time order")
    return tuple(out)


def plan_formation(
    spec: FormationSpec, positions: np.ndarray, robots: np.ndarray, shape=None, scale=None
) -> FormationPlan:
    """Slot goals and formation graph for the robots ``robots`` now at ``positions`` (M', 2).

    ``shape``/``scale`` override the spec's (a reshape event); with fewer robots than the
    spec's template (after a removal) a polygon becomes the polygon with that many corners
    and an explicit template keeps the assigned robots' points.
    """
    M = len(robots)
    shape = shape or spec.shape
    scale = scale or spec.scale
    if spec.edges is not None and shape is None:  # explicit edges: no goals, fixed graph
        ids = {int(r): i for i, r in enumerate(robots)}
        keep = [k for k, (i, j) in enumerate(spec.edges) if i in ids and j in ids]
        edges = np.array([spec.edges[k] for k in keep], dtype=int).reshape(-1, 2)
        lengths = np.array([spec.lengths[k] for k in keep])
        return FormationPlan(np.asarray(robots), None, edges, lengths)
    if shape is not None:
        if shape in _POLYGONS and M != _POLYGONS[shape]:
            shape = {3: "triangle", 4: "square", 5: "pentagon", 6: "hexagon"}.get(M, "circle")
        template = template_points(shape, M, scale)
    else:
        template = np.array(spec.points, dtype=float)
    centroid = np.asarray(spec.goal if spec.goal is not None else positions.mean(axis=0))
    if spec.assignment == "fixed":
        assignment = np.arange(M)
        orientation = 0.0 if spec.orientation is None else spec.orientation
        goals = place_formation(template[:M], centroid, orientation)[assignment]
        used = template[:M]
    elif spec.orientation is None:
        assignment, orientation, goals = best_placement(positions, template, centroid)
        used = template[assignment]
    else:
        slots = place_formation(template, centroid, spec.orientation)
        assignment = assign_slots(positions, slots)
        goals = slots[assignment]
        used = template[assignment]
    graph = current_position_graph(positions) if spec.graph == "current" else delaunay_graph(used)
    ids = np.asarray(robots, dtype=int)
    edges = ids[graph.edges] if graph.edges.size else np.zeros((0, 2), dtype=int)
    return FormationPlan(ids, goals, edges, np.asarray(graph.lengths, dtype=float))

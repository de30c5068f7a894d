import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sqp_formation.errors import ConfigError, DimensionError
from sqp_formation.formation_graph import (
    SHAPES,
    FormationGraph,
    assign_slots,
    best_placement,
    current_position_graph,
    delaunay_graph,
    graph_from_edges,
    place_formation,
    template_points,
    voronoi,
)

GOLDEN = (1.0 + math.sqrt(5.0)) / 2.0
POLYGONS = {"triangle": 3, "square": 4, "pentagon": 5, "hexagon": 6}


def brute_force_cost(positions, slots):
    best = math.inf
    for chosen in itertools.permutations(range(len(slots)), len(positions)):
        best = min(best, float(np.sum((positions - slots[list(chosen)]) ** 2)))
    return best


def total_cost(positions, slots, assignment):
    return float(np.sum((positions - slots[assignment]) ** 2))


def assert_valid_graph(graph):
    edges = graph.edges
    assert edges.ndim == 2 and edges.shape[1] == 2
    assert np.all(edges[:, 0] < edges[:, 1])
    assert [tuple(e) for e in edges.tolist()] == sorted({tuple(e) for e in edges.tolist()})
    assert graph.lengths.shape == (len(edges),)


# --- assignment ---------------------------------------------------------------------------


@pytest.mark.parametrize("robots", range(1, 7))
def test_assignment_is_optimal(robots):
    rng = np.random.default_rng(100 + robots)
    for _ in range(5):
        positions = rng.uniform(-5.0, 5.0, size=(robots, 2))
        slots = rng.uniform(-5.0, 5.0, size=(robots, 2))
        assignment = assign_slots(positions, slots)
        assert sorted(assignment.tolist()) == list(range(robots))
        assert total_cost(positions, slots, assignment) == pytest.approx(
            brute_force_cost(positions, slots), abs=1e-9
        )


@pytest.mark.parametrize("robots", range(1, 5))
def test_assignment_with_more_slots_takes_the_best(robots):
    rng = np.random.default_rng(7 + robots)
    positions = rng.uniform(-3.0, 3.0, size=(robots, 2))
    slots = rng.uniform(-3.0, 3.0, size=(robots + 2, 2))
    assignment = assign_slots(positions, slots)
    assert len(set(assignment.tolist())) == robots
    assert total_cost(positions, slots, assignment) == pytest.approx(
        brute_force_cost(positions, slots), abs=1e-9
    )


def test_robots_already_on_slots_stay():
    slots = template_points("hexagon", 6, 1.0)
    order = np.array([3, 0, 5, 1, 4, 2])
    assert assign_slots(slots[order], slots).tolist() == order.tolist()


# --- Delaunay graphs -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("shape", "edges"), [("triangle", 3), ("square", 5), ("pentagon", 7), ("hexagon", 9)]
)
def test_polygon_graph_edge_counts(shape, edges):
    graph = delaunay_graph(template_points(shape, POLYGONS[shape], 1.5))
    assert len(graph.edges) == edges
    assert not graph.degenerate
    assert_valid_graph(graph)


def test_pentagon_lengths_are_sides_and_golden_diagonals():
    graph = delaunay_graph(template_points("pentagon", 5, 1.5))
    pairs = list(zip(graph.edges.tolist(), graph.lengths.tolist(), strict=True))
    sides = [d for (i, j), d in pairs if (j - i) % 5 in (1, 4)]
    diagonals = [d for (i, j), d in pairs if (j - i) % 5 in (2, 3)]
    assert len(sides) == 5 and len(diagonals) == 2
    np.testing.assert_allclose(sides, 1.5, atol=1e-12)
    np.testing.assert_allclose(diagonals, 1.5 * GOLDEN, atol=1e-12)


def test_lengths_are_template_distances():
    points = template_points("grid", 9, 0.7)
    graph = delaunay_graph(points)
    assert len(graph.edges) == 16  # 12 lattice edges + one diagonal per cell
    for (i, j), d in zip(graph.edges.tolist(), graph.lengths, strict=True):
        assert d == pytest.approx(np.linalg.norm(points[i] - points[j]))
    np.testing.assert_array_equal(graph.points, points)


def test_neighbours_of_a_square():
    graph = delaunay_graph(template_points("square", 4, 2.0))
    degrees = sorted(len(graph.neighbours(i)) for i in range(4))
    assert degrees == [2, 2, 3, 3]
    for i in range(4):
        for j, d in graph.neighbours(i).items():
            assert graph.neighbours(j)[i] == d
            assert d == pytest.approx(2.0 if (j - i) % 2 else 2.0 * math.sqrt(2.0))


def test_two_robots_give_one_degenerate_edge():
    graph = delaunay_graph([[0.0, 0.0], [3.0, 4.0]])
    assert graph.degenerate
    assert graph.edges.tolist() == [[0, 1]]
    assert graph.lengths.tolist() == pytest.approx([5.0])
    assert graph.neighbours(0) == {1: pytest.approx(5.0)}


def test_collinear_points_give_a_path_in_order_along_the_line():
    # four points on a slanted line, listed out of order: 2, 0, 3, 1 along the line
    t = np.array([1.0, 3.0, 0.0, 4.5])
    points = np.column_stack((2.0 + 0.6 * t, -1.0 + 0.8 * t))
    graph = delaunay_graph(points)
    assert graph.degenerate
    assert graph.edges.tolist() == [[0, 1], [0, 2], [1, 3]]  # path 2-0-1-3
    np.testing.assert_allclose(graph.lengths, [2.0, 1.0, 1.5])


def test_line_template_is_a_path():
    graph = delaunay_graph(template_points("line", 4, 1.2))
    assert graph.degenerate
    assert graph.edges.tolist() == [[0, 1], [1, 2], [2, 3]]
    np.testing.assert_allclose(graph.lengths, 1.2)


def test_single_robot_has_no_edges():
    graph = delaunay_graph([[1.0, 2.0]])
    assert graph.degenerate
    assert graph.edges.shape == (0, 2)
    assert graph.lengths.shape == (0,)
    assert graph.neighbours(0) == {}
    assert graph.robots == 1


def test_current_position_graph_uses_current_distances():
    rng = np.random.default_rng(5)
    positions = rng.uniform(-4.0, 4.0, size=(8, 2))
    graph = current_position_graph(positions)
    assert not graph.degenerate
    assert_valid_graph(graph)
    for (i, j), d in zip(graph.edges.tolist(), graph.lengths, strict=True):
        assert d == pytest.approx(np.linalg.norm(positions[i] - positions[j]))


@settings(max_examples=60, deadline=None)
@given(st.integers(3, 12), st.integers(0, 2**32 - 1))
def test_random_triangulation_edge_count_matches_euler(robots, seed):
    """A triangulation of M points with h on the hull boundary has 3M - 3 - h edges."""
    from scipy.spatial import ConvexHull

    points = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(robots, 2))
    graph = delaunay_graph(points)
    assert_valid_graph(graph)
    hull = len(ConvexHull(points).vertices)  # random points: no three collinear
    assert len(graph.edges) == 3 * robots - 3 - hull


def test_graph_is_read_only():
    graph = delaunay_graph(template_points("pentagon", 5, 1.0))
    with pytest.raises(ValueError):
        graph.lengths[0] = 2.0
    with pytest.raises(AttributeError):
        graph.degenerate = True


# --- explicit edges ------------------------------------------------------------------------


def test_graph_from_edges_sorts_and_keeps_lengths_with_their_edges():
    graph = graph_from_edges([[2, 1], [0, 2], [0, 1]], [3.0, 2.0, 1.0], robots=4)
    assert graph.edges.tolist() == [[0, 1], [0, 2], [1, 2]]
    assert graph.lengths.tolist() == [1.0, 2.0, 3.0]
    assert graph.points is None and graph.robots == 4 and not graph.degenerate
    assert graph.neighbours(2) == {0: 2.0, 1: 3.0}
    assert graph.neighbours(3) == {}


def test_graph_from_edges_accepts_numpy():
    graph = graph_from_edges(np.array([[0, 1]]), np.array([1.5]), np.int64(2))
    assert graph.edges.tolist() == [[0, 1]] and graph.lengths.tolist() == [1.5]


def test_direct_construction_checks_invariants():
    with pytest.raises(DimensionError, match="edges"):
        FormationGraph(np.array([[1, 0]]), np.array([1.0]), np.zeros((2, 2)))
    with pytest.raises(DimensionError, match="lengths"):
        FormationGraph(np.array([[0, 1]]), np.array([-1.0]), np.zeros((2, 2)))


# --- templates -----------------------------------------------------------------------------


@pytest.mark.parametrize("shape", list(POLYGONS))
@pytest.mark.parametrize("scale", [0.3, 1.5, 4.0])
def test_polygon_sides_equal_scale(shape, scale):
    n = POLYGONS[shape]
    points = template_points(shape, n, scale)
    assert points.shape == (n, 2)
    sides = np.linalg.norm(points - np.roll(points, -1, axis=0), axis=1)
    np.testing.assert_allclose(sides, scale, rtol=1e-12)
    np.testing.assert_allclose(points.mean(axis=0), 0.0, atol=1e-12)
    # first vertex along +x
    assert points[0, 1] == pytest.approx(0.0, abs=1e-12) and points[0, 0] > 0.0


@settings(max_examples=80, deadline=None)
@given(
    st.sampled_from(["line", "grid", "circle"]),
    st.integers(1, 30),
    st.floats(0.05, 20.0, allow_nan=False),
)
def test_templates_are_centred(shape, robots, scale):
    points = template_points(shape, robots, scale)
    assert points.shape == (robots, 2)
    np.testing.assert_allclose(points.mean(axis=0), 0.0, atol=1e-9 * scale)


@pytest.mark.parametrize("robots", [2, 3, 7, 12])
def test_circle_chord_equals_scale(robots):
    points = template_points("circle", robots, 1.3)
    chords = np.linalg.norm(points - np.roll(points, -1, axis=0), axis=1)
    np.testing.assert_allclose(chords, 1.3, rtol=1e-12)
    radii = np.linalg.norm(points, axis=1)
    np.testing.assert_allclose(radii, radii[0], rtol=1e-12)


def test_line_is_abreast():
    points = template_points("line", 5, 0.8)
    np.testing.assert_allclose(points[:, 0], 0.0)
    np.testing.assert_allclose(np.diff(points[:, 1]), 0.8)


@pytest.mark.parametrize(("robots", "columns"), [(1, 1), (4, 2), (5, 3), (9, 3), (10, 4)])
def test_grid_spacing(robots, columns):
    points = template_points("grid", robots, 0.9)
    rounded = np.round(points / 0.9 - points[0] / 0.9, 9)
    np.testing.assert_allclose(rounded, np.round(rounded))  # on a lattice of spacing 0.9
    assert len(np.unique(rounded[:, 1])) == columns
    assert len(np.unique(rounded[:, 0])) == math.ceil(robots / columns)
    if robots > 1:
        gaps = np.linalg.norm(points[:, None] - points[None], axis=2)
        assert gaps[gaps > 0].min() == pytest.approx(0.9)


def test_single_robot_templates():
    for shape in ("line", "grid", "circle"):
        np.testing.assert_array_equal(template_points(shape, 1, 2.0), [[0.0, 0.0]])


# --- bad input -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: assign_slots(np.zeros((3, 2)), np.ones((2, 2))), r"^formation: fewer .*\(2\)"),
        (
            lambda: best_placement(np.zeros((4, 2)), template_points("triangle", 3, 1), [0, 0]),
            r"^formation: fewer template points \(3\) than robots \(4\)",
        ),
        (lambda: template_points("circle", 4, 0.0), r"^formation\.scale: must be positive"),
        (lambda: template_points("circle", 4, -1.0), r"^formation\.scale: must be positive"),
        (lambda: template_points("circle", 4, float("nan")), r"^formation\.scale: .*finite"),
        (lambda: template_points("circle", 4, "big"), r"^formation\.scale: expected a number"),
        (lambda: template_points("star", 4, 1.0), r"^formation\.shape: must be one of 'line'"),
        (lambda: template_points("pentagon", 4, 1.0), r"^formation\.shape: .*needs exactly 5"),
        (lambda: template_points("square", 3, 1.0), r"^formation\.shape: .*needs exactly 4"),
        (lambda: template_points("line", 0, 1.0), r"^robots: must be >= 1"),
        (
            lambda: graph_from_edges([[0, 1], [1, 3]], [1.0, 1.0], 3),
            r"^formation\.edges\[1\]: robot 3 does not exist",
        ),
        (
            lambda: graph_from_edges([[0, -1]], [1.0], 3),
            r"^formation\.edges\[0\]: robot -1 does not exist",
        ),
        (
            lambda: graph_from_edges([[0, 1], [2, 2]], [1.0, 1.0], 3),
            r"^formation\.edges\[1\]: self-loop",
        ),
        (
            lambda: graph_from_edges([[0, 1], [1, 0]], [1.0, 1.0], 3),
            r"^formation\.edges\[1\]: duplicate of formation\.edges\[0\]",
        ),
        (lambda: graph_from_edges([[0, 1.5]], [1.0], 3), r"^formation\.edges\[0\]: expected a"),
        (
            lambda: graph_from_edges([[0, 1], [1, 2]], [1.0, -2.0], 3),
            r"^formation\.lengths\[1\]: must be positive",
        ),
        (
            lambda: graph_from_edges([[0, 1]], [float("inf")], 3),
            r"^formation\.lengths\[0\]: must be finite",
        ),
        (
            lambda: graph_from_edges([[0, 1]], [1.0, 2.0], 3),
            r"^formation\.lengths: expected 1 lengths",
        ),
        (lambda: delaunay_graph([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]]), r"^points: .*coincide"),
        (lambda: current_position_graph([[1.0, 1.0], [1.0, 1.0]]), r"^positions: .*coincide"),
        (lambda: delaunay_graph(template_points("square", 4, 1)).neighbours(4), r"^robot:"),
    ],
)
def test_bad_input(call, match):
    with pytest.raises(ConfigError, match=match):
        call()


@pytest.mark.parametrize(
    "points", [np.zeros((0, 2)), np.zeros((3, 3)), [[0.0, np.nan]], "abc", [1.0, 2.0]]
)
def test_bad_point_arrays(points):
    with pytest.raises(DimensionError, match=r"^points"):
        delaunay_graph(points)


def test_unknown_shape_lists_all_shapes():
    with pytest.raises(ConfigError) as info:
        template_points("octagon", 8, 1.0)
    for shape in SHAPES:
        assert repr(shape) in str(info.value)
    assert info.value.field == "formation.shape"


# --- placement -----------------------------------------------------------------------------


def test_place_formation_rotates_then_translates():
    template = template_points("square", 4, 2.0)
    placed = place_formation(template, [5.0, -1.0], math.pi / 2)
    np.testing.assert_allclose(placed.mean(axis=0), [5.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(placed[0], [5.0, -1.0 + math.sqrt(2.0)], atol=1e-12)
    dists = np.linalg.norm(placed - np.roll(placed, -1, axis=0), axis=1)
    np.testing.assert_allclose(dists, 2.0)


@pytest.mark.parametrize("seed", range(20))
def test_free_orientation_never_costs_more(seed):
    rng = np.random.default_rng(seed)
    shape = rng.choice(["triangle", "square", "pentagon", "hexagon", "line", "grid", "circle"])
    robots = POLYGONS.get(str(shape), int(rng.integers(1, 8)))
    template = template_points(str(shape), robots, float(rng.uniform(0.5, 2.0)))
    positions = rng.uniform(-6.0, 6.0, size=(robots, 2))
    centroid = rng.uniform(-3.0, 3.0, size=2)
    a_free, angle_free, goals_free = best_placement(positions, template, centroid)
    a_fixed, angle_fixed, goals_fixed = best_placement(
        positions, template, centroid, free_orientation=False
    )
    assert angle_fixed == 0.0
    assert 0.0 <= angle_free < 2.0 * math.pi
    cost_free = float(np.sum((positions - goals_free) ** 2))
    cost_fixed = float(np.sum((positions - goals_fixed) ** 2))
    assert cost_free <= cost_fixed + 1e-12
    np.testing.assert_allclose(goals_free, place_formation(template, centroid, angle_free)[a_free])
    np.testing.assert_allclose(goals_fixed, template[a_fixed] + centroid)


def test_best_placement_finds_the_rotated_formation():
    template = template_points("line", 3, 1.0)  # abreast along y
    positions = place_formation(template, [2.0, 2.0], math.pi / 2)[[2, 0, 1]]  # along x
    assignment, angle, goals = best_placement(positions, template, [2.0, 2.0], orientations=4)
    np.testing.assert_allclose(goals, positions, atol=1e-12)
    assert angle in (pytest.approx(math.pi / 2), pytest.approx(3 * math.pi / 2))
    assert sorted(assignment.tolist()) == [0, 1, 2]


# --- Voronoi -------------------------------------------------------------------------------


def test_voronoi_only_for_non_collinear_points():
    assert voronoi([[0.0, 0.0], [1.0, 0.0]]) is None
    assert voronoi(template_points("line", 4, 1.0)) is None
    diagram = voronoi(template_points("pentagon", 5, 1.0))
    assert diagram is not None and len(diagram.point_region) == 5


def test_importing_the_controller_and_the_cli_leaves_scipy_optimize_and_spatial_unloaded():
    """They are imported where a graph, a Voronoi diagram or an assignment is built: a
    robot's agent, ``--help`` or a run without a formation never pays for them; building a
    graph loads them."""
    import subprocess
    import sys

    code = (
        "import sys, sims.cli, sqp_formation.runtime.agent\n"
        "print(sorted(m for m in ('scipy.optimize', 'scipy.spatial') if m in sys.modules))\n"
        "from sqp_formation.formation_graph import delaunay_graph\n"
        "delaunay_graph([[0, 0], [1, 0], [0, 1]])\n"
        "print('scipy.spatial' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.split("\n")[:2] == ["[]", "True"], out.stdout + out.stderr

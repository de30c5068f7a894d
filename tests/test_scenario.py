"""Scenario files: every bad value is named by its dotted field path."""

import math

import numpy as np
import pytest

from sims.scenario import builtin_names, load_scenario, parse_scenario
from sqp_formation import ConfigError


def base() -> dict:
    return {
        "name": "t",
        "robots": [{"start": [0.0, 0.0, 0.0], "goal": [4.0, 0.0, 0.0]}],
        "obstacles": [{"position": [2.0, 0.05], "radius": 0.5}],
    }


def with_(path, value):
    data = base()
    target = data
    *head, last = path
    for key in head:
        target = target[key]
    if value is DELETE:
        del target[last]
    else:
        target[last] = value
    return data


DELETE = object()

CASES = [
    (with_(["robots", 0, "goal"], DELETE), r"^robots\[0\]\.goal: missing"),
    (with_(["robots"], []), r"^robots: need at least one"),
    (with_(["robots", 0, "start"], [0.0, 0.0]), r"^robots\[0\]\.start: expected 3 numbers"),
    (with_(["robots", 0, "start"], "origin"), r"^robots\[0\]\.start: expected a list"),
    (with_(["obstacles", 0, "radius"], "big"), r"^obstacles\[0\]\.radius: expected a number"),
    (with_(["obstacles", 0, "radius"], -0.5), r"^obstacles\[0\]\.radius: must be positive"),
    (with_(["obstacles", 0, "radius"], 0.0), r"^obstacles\[0\]\.radius: must be positive"),
    (
        with_(["obstacles", 0, "position"], [math.nan, 0.0]),
        r"^obstacles\[0\]\.position\[0\]: must be finite",
    ),
    (with_(["robots", 0, "goal"], [2.1, 0.0, 0.0]), r"^robots\[0\]\.goal: inside obstacles\[0\]"),
    (with_(["robots", 0, "start"], [1.9, 0.0, 0.0]), r"^robots\[0\]\.start: inside obstacles\[0\]"),
    (with_(["controller"], {"horizon": 0}), r"^controller\.horizon: must be >= 1"),
    (with_(["controller"], {"horizon": 2.5}), r"^controller\.horizon: expected an integer"),
    (with_(["controller"], {"dt": math.inf}), r"^controller\.dt: must be finite"),
    (with_(["controller"], {"horizn": 20}), r"^controller\.horizn: unknown key"),
    (
        with_(["controller"], {"robot": {"radius": -1}}),
        r"^controller\.robot\.radius: must be positive",
    ),
    (
        with_(["controller"], {"relaxation": {"obstacle": {"mode": "squishy"}}}),
        r"^controller\.relaxation\.obstacle\.mode: must be one of",
    ),
    (
        with_(["controller"], {"relaxation": {"wall": {}}}),
        r"^controller\.relaxation\.wall: unknown",
    ),
    (with_(["duration"], -1.0), r"^duration: must be positive"),
    (with_(["colour"], "red"), r"^colour: unknown key"),
    (
        with_(["map"], {"x": [3.0, -3.0], "y": [-3.0, 3.0]}),
        r"^controller\.map_bounds\.x: need min < max",
    ),
    (
        with_(["map"], {"x": [-1.0, 1.0], "y": [-3.0, 3.0]}),
        r"^robots\[0\]\.goal: x = 4.0 is outside the map",
    ),
]


@pytest.mark.parametrize(("data", "pattern"), CASES)
def test_bad_scenario_values_name_the_field(data, pattern):
    with pytest.raises(ConfigError, match=pattern) as info:
        parse_scenario(data)
    assert "\n" not in str(info.value)


def test_overlapping_starts_are_rejected():
    data = base()
    data["robots"].append({"start": [0.1, 0.0, 0.0], "goal": [0.0, 2.0, 0.0]})
    with pytest.raises(ConfigError, match=r"^robots\[1\]\.start: overlaps robots\[0\]"):
        parse_scenario(data)


def test_unknown_scenario_name_lists_the_builtins():
    with pytest.raises(ConfigError, match=r"unknown scenario 'nope'.*obstacle"):
        load_scenario("nope")


def test_invalid_toml_is_a_config_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("robots = [[[")
    with pytest.raises(ConfigError, match=r"^scenario: not valid TOML"):
        load_scenario(str(path))


def test_builtins_load_with_the_issue_geometry():
    assert {"single", "obstacle", "dynamic_obstacle"} <= set(builtin_names())
    single = load_scenario("single")
    assert single.robots[0].start == (0.0, 0.0, 0.0)
    assert single.robots[0].goal == pytest.approx((3.0, 2.0, math.pi / 2))
    ob = load_scenario("obstacle")
    assert ob.robots[0].goal == (4.0, 0.0, 0.0)
    assert ob.obstacles[0].position == (2.0, 0.05) and ob.obstacles[0].radius == 0.5
    dyn = load_scenario("dynamic_obstacle")
    assert dyn.obstacles[0].velocity == (-0.4, 0.0) and dyn.obstacles[0].radius == 0.3
    assert dyn.robots[0].goal == (5.0, 0.0, 0.0)


def test_defaults_are_the_thesis_table_5_1():
    c = load_scenario("obstacle").controller
    assert c.mpc.dt == 0.2 and c.mpc.horizon == 20
    assert c.mpc.state_weight == (10, 10, 0.1) == c.mpc.terminal_weight
    assert c.mpc.input_weight == (0.5, 0.001, 0.05)
    assert c.mpc.effort_weight == (0.5, 20, 0.05)
    assert (c.mpc.v_max, c.mpc.omega_max) == (0.8, 0.6)
    assert (c.robot.radius, c.robot.safety_distance) == (0.08, 0.32)
    assert c.robot.safety_radius == pytest.approx(0.40)


def test_settings_set_the_named_fields_and_leave_the_rest():
    base = load_scenario("swap4")
    s = base.with_settings(
        [
            "solver.eps_rel=1e-4",
            "solver.origin=robot",
            "formation.damping = 250",
            "sqp.hold_check=false",
            "relaxation.robot.l1_weight=5000",
            "horizon=30",
        ]
    )
    c, b = s.controller, base.controller
    assert (c.solver.eps_rel, c.solver.origin) == (1e-4, "robot")
    assert c.formation.damping == 250.0 and c.sqp.hold_check is False
    assert b.formation.damping != 250.0 and b.sqp.hold_check is True
    assert c.relaxation.robot.l1_weight == 5000.0 and c.mpc.horizon == 30
    assert c.relaxation.obstacle == b.relaxation.obstacle
    assert c.solver.eps_abs == b.solver.eps_abs and c.mpc.v_max == b.mpc.v_max
    assert s.robots == base.robots and base.with_settings([]) == base


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("solver.nosuch=1", r"--set solver.nosuch: unknown key \(known: .*eps_rel"),
        (
            "relaxation.people.l1_weight=1",
            r"--set relaxation.people.l1_weight: unknown key \(known: formation, map",
        ),
        ("solver.eps_rel.x=1", r"--set solver.eps_rel.x: has no fields"),
        ("sqp.crawl_cone=maybe", r"--set sqp.crawl_cone: expected true or false"),
        ("map_bounds=[1, 2]", r"--set map_bounds: set the map in the scenario file"),
        ("=3", r"--set: expected KEY=VALUE"),
    ],
)
def test_bad_settings_name_the_key(text, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_scenario("swap4").with_settings([text])


def test_random_scenario_is_deterministic_in_its_seed_and_spaced():
    from sims.scenario import RANDOM_SPACING, load_scenario

    a = load_scenario("random", robots=16, seed=5)
    b = load_scenario("random", robots=16, seed=5)
    c = load_scenario("random", robots=16, seed=6)
    assert a == b and a != c
    starts = np.array([r.start[:2] for r in a.robots])
    goals = np.array([r.goal[:2] for r in a.robots])
    side = np.sqrt(16 * 4.0)
    for points in (starts, goals):
        gaps = np.hypot(*(points[:, None] - points[None]).transpose(2, 0, 1))
        gaps[np.diag_indices(16)] = np.inf
        assert gaps.min() >= RANDOM_SPACING
        assert points.min() >= 0.0 and points.max() <= side


def test_random_scenario_places_its_obstacles_clear_of_starts_and_goals():
    from sims.scenario import load_scenario

    s = load_scenario("random", robots=6, density=6.0, seed=1, obstacles=3)
    assert len(s.obstacles) == 3
    keep_out = s.controller.robot.safety_radius
    for r in s.robots:
        for o in s.obstacles:
            for p in (r.start, r.goal):
                assert np.hypot(p[0] - o.position[0], p[1] - o.position[1]) > o.radius + keep_out


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"robots": 0}, "robots"),
        ({"density": -1.0}, "density"),
        ({"robots": 50, "density": 0.5}, "density"),
        ({"obstacles": -1}, "obstacles"),
    ],
)
def test_random_scenario_rejects_bad_input_naming_the_field(kwargs, field):
    from sims.scenario import load_scenario

    with pytest.raises(ConfigError, match=field):
        load_scenario("random", **kwargs)


def test_only_random_takes_a_density():
    from sims.scenario import load_scenario

    with pytest.raises(ConfigError, match="density"):
        load_scenario("swap4", density=3.0)


def test_qp_slots_are_fitted_to_what_the_scenario_can_fill():
    swap4 = load_scenario("swap4").controller
    assert (swap4.max_obstacles, swap4.avoidance.max_neighbours) == (0, 4)
    lone = load_scenario("obstacle").controller
    assert (lone.max_obstacles, lone.avoidance.max_neighbours) == (1, 0)
    assert load_scenario("narrow_passage").controller.max_obstacles == 2
    crowd = load_scenario("circle", robots=16).controller
    assert (crowd.max_obstacles, crowd.avoidance.max_neighbours) == (0, 4)
    assert load_scenario("random", robots=4, obstacles=2).controller.max_obstacles == 2
    assert load_scenario("random", robots=4, obstacles=6).controller.max_obstacles == 4
    # a count the scenario's table sets is kept, and so is one set afterwards
    data = base()
    data["controller"] = {"max_obstacles": 3, "avoidance": {"max_neighbours": 2}}
    kept = parse_scenario(data).controller
    assert (kept.max_obstacles, kept.avoidance.max_neighbours) == (3, 2)
    assert load_scenario("swap4").with_settings(["max_obstacles=4"]).controller.max_obstacles == 4


def test_unfillable_slots_do_not_change_the_step():
    """A slot nothing fills has infinite bounds and a slack at zero: solved exactly
    (Clarabel at 1e-10), swap4's first 5 s (the crossing, where the robot rows bind) give
    the same plans with and without them."""
    pytest.importorskip("qpsolvers")
    pytest.importorskip("clarabel")
    from dataclasses import replace

    from sims.simulator import simulate

    fitted = load_scenario("swap4").with_solver("clarabel", eps_abs=1e-10, eps_rel=1e-10)
    fitted = replace(fitted, duration=5.0)
    wide = fitted.with_settings(["max_obstacles=4"])
    assert wide.controller.max_obstacles == 4
    a, b = simulate(fitted), simulate(wide)
    assert a.states.shape == b.states.shape == (26, 4, 3)
    # at the solver's precision (with 1 neighbour slot instead of 4 they differ by 0.27 m)
    np.testing.assert_allclose(a.states, b.states, rtol=0, atol=1e-6)
    np.testing.assert_allclose(a.plans[..., :2], b.plans[..., :2], rtol=0, atol=1e-5)

"""The safety layer's guarantee (``sqp_formation.safety``): synchronous, noise-free, exact
positions, every robot layered: a pair at least 2 r_safety apart stays so after a step."""

import platform
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sims.metrics import run_metrics, separation_metrics
from sims.noise import ProcessNoise
from sims.scenario import RobotSpec, load_scenario
from sims.simulator import simulate
from sqp_formation.config import AvoidanceConfig, ControllerConfig
from sqp_formation.controller import SQPController
from sqp_formation.errors import ConfigError
from sqp_formation.messages import PlanMessage
from sqp_formation.reference import ReferenceController
from sqp_formation.safety import (
    SafetyLayer,
    buffered_cell,
    lens_bound,
    obstacle_halfplanes,
    right_hand_step,
    safe_step,
)

R_SAFETY, DT, V_MAX = 0.4, 0.2, 1.0


def _crowd(rng: np.random.Generator, count: int, touching: bool = False) -> np.ndarray:
    """``count`` positions pairwise at least 2 r_safety apart, in a square sized to be
    crowded (the robots reach each other within one step); ``touching``: most of them
    placed 2 r_safety to 2 r_safety / cos(0.2) from one already placed, so that robots sit
    on (biased) cell boundaries and in their cells' corners, where the layer pins them."""
    side = 0.9 * np.sqrt(count)
    points: list[np.ndarray] = []
    while len(points) < count:
        if touching and points and rng.uniform() < 0.8:
            angle = rng.uniform(-np.pi, np.pi)
            gap = 2 * R_SAFETY * rng.choice([1.0, rng.uniform(1.0, 1.0 / np.cos(0.2))])
            p = points[rng.integers(len(points))] + gap * np.array([np.cos(angle), np.sin(angle)])
        else:
            p = rng.uniform(0.0, side, 2)
        if all(np.hypot(*(p - q)) >= 2 * R_SAFETY for q in points):
            points.append(p)
    return np.array(points)


@st.composite
def crowds(draw):
    """A crowd of 3-10 robots (loose or touching) and their planned velocities (within
    v_max), from a seed."""
    count = draw(st.integers(3, 10))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    positions = _crowd(rng, count, touching=draw(st.booleans()))
    angles = rng.uniform(-np.pi, np.pi, count)
    speeds = V_MAX * np.sqrt(rng.uniform(0.0, 1.0, count))
    speeds[rng.uniform(size=count) < 0.5] = V_MAX  # half of them at full speed
    velocities = speeds[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return positions, velocities


def _messages(positions: np.ndarray, k: int) -> list[PlanMessage]:
    """What every robot shared at k - 1: samples 0 and 1, the latter where it is now."""
    return [
        PlanMessage(j, k - 1, (k - 1) * DT, np.array([0, 1]), np.stack([p - 0.01, p]))
        for j, p in enumerate(positions)
    ]


def _fly(layers, positions, planned, messages, k) -> np.ndarray:
    """Every robot's layered velocity for one synchronous step."""
    pairs = zip(layers, positions, planned, strict=True)
    return np.array([layer.velocity(p, v, messages, k) for layer, p, v in pairs])


@settings(max_examples=300, deadline=None)
@given(crowds(), st.sampled_from([0.0, 0.2, -0.5]))
def test_one_synchronous_step_keeps_every_pair_at_least_two_safety_radii_apart(crowd, bias):
    positions, planned = crowd
    k = 7
    messages = _messages(positions, k)
    layers = [SafetyLayer(i, R_SAFETY, DT, V_MAX, bias) for i in range(len(positions))]
    flown = _fly(layers, positions, planned, messages, k)
    assert np.all(np.hypot(flown[:, 0], flown[:, 1]) <= V_MAX + 1e-12)
    after = positions + DT * flown
    gaps = np.hypot(*(after[:, None] - after[None]).transpose(2, 0, 1))
    gaps[np.diag_indices(len(after))] = np.inf
    assert gaps.min() >= 2 * R_SAFETY - 1e-9


def _plan_messages(positions: np.ndarray, following: np.ndarray, k: int) -> list[PlanMessage]:
    """What every robot shared at k - 1: samples 0, 1 (where it is now) and 2 (where its
    plan went at k + 1)."""
    return [
        PlanMessage(j, k - 1, (k - 1) * DT, np.array([0, 1, 2]), np.stack([p - 0.01, p, q]))
        for j, (p, q) in enumerate(zip(positions, following, strict=True))
    ]


@settings(max_examples=300, deadline=None)
@given(crowds(), st.sampled_from([0.0, 0.2, -0.5]), st.integers(0, 2**32 - 1))
def test_with_sliding_lines_one_synchronous_step_keeps_every_pair_apart(crowd, bias, seed):
    positions, planned = crowd
    # the plans' next positions: anywhere within v_max dt of where each robot is now
    rng = np.random.default_rng(seed)
    angle = rng.uniform(-np.pi, np.pi, len(positions))
    reach = V_MAX * DT * np.sqrt(rng.uniform(0.0, 1.0, len(positions)))
    following = positions + reach[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    k = 7
    messages = _plan_messages(positions, following, k)
    layers = [SafetyLayer(i, R_SAFETY, DT, V_MAX, bias, slide=True) for i in range(len(positions))]
    flown = np.array(
        [
            layer.velocity(p, v, messages, k, mine=messages[i])
            for i, (layer, p, v) in enumerate(zip(layers, positions, planned, strict=True))
        ]
    )
    assert np.all(np.hypot(flown[:, 0], flown[:, 1]) <= V_MAX + 1e-12)
    after = positions + DT * flown
    gaps = np.hypot(*(after[:, None] - after[None]).transpose(2, 0, 1))
    gaps[np.diag_indices(len(after))] = np.inf
    assert gaps.min() >= 2 * R_SAFETY - 1e-9


def test_a_slid_line_is_one_common_line_where_both_robots_can_stand_still():
    rng = np.random.default_rng(3)
    for _ in range(200):
        here = rng.uniform(-1.0, 1.0, 2)
        angle = rng.uniform(-np.pi, np.pi)
        there = here + rng.uniform(0.8, 1.6) * np.array([np.cos(angle), np.sin(angle)])
        mine_next, their_next = here + rng.uniform(-0.2, 0.2, 2), there + rng.uniform(-0.2, 0.2, 2)
        mine = buffered_cell(
            here, there[None], np.zeros(1), R_SAFETY, 0.2, (here, mine_next, their_next[None])
        )
        theirs = buffered_cell(
            there, here[None], np.zeros(1), R_SAFETY, 0.2, (there, their_next, mine_next[None])
        )
        np.testing.assert_array_equal(mine[0], -theirs[0])
        # the same line n . p = c: my offset c - r, theirs -c - r (each rounded once)
        assert abs((mine[1][0] + R_SAFETY) + (theirs[1][0] + R_SAFETY)) <= 1e-15
        assert mine[0] @ here <= mine[1][0] + 1e-12 and theirs[0] @ there <= theirs[1][0] + 1e-12


def test_sliding_lets_a_follower_close_up_behind_a_robot_that_moves_away():
    # a leader 1.0 m ahead whose plan moves 0.15 m on, mine 0.15 m: the bisector lets me
    # 0.1 m on, the slid line my whole planned step
    here, there = np.zeros(2), np.array([1.0, 0.0])
    mine_next, their_next = np.array([0.15, 0.0]), np.array([1.15, 0.0])
    v = np.array([0.75 * V_MAX, 0.0])
    still = buffered_cell(here, there[None], np.zeros(1), R_SAFETY)
    slid = buffered_cell(
        here, there[None], np.zeros(1), R_SAFETY, 0.0, (here, mine_next, their_next[None])
    )
    assert safe_step(here, v, *still, DT, V_MAX)[0] == pytest.approx(0.1 / DT)
    assert safe_step(here, v, *slid, DT, V_MAX) is v
    # and the leader, given the same line, can stand still, but step back only 0.05 m
    theirs = buffered_cell(
        there, here[None], np.zeros(1), R_SAFETY, 0.0, (there, their_next, mine_next[None])
    )
    assert theirs[0] @ there <= theirs[1][0] + 1e-12
    assert theirs[0] @ (there + np.array([-0.06, 0.0])) > theirs[1][0]
    # where the bisector already lets both plans through, the line does not move
    near_next = np.array([0.05, 0.0])
    unmoved = buffered_cell(
        here, there[None], np.zeros(1), R_SAFETY, 0.0, (here, near_next, their_next[None])
    )
    np.testing.assert_array_equal(unmoved[1], still[1])


def test_with_sliding_lines_swap4_keeps_the_distance_within_the_issues_path():
    # the layer alone lengthens swap4 to 7.311 m (its cell keeps pairs 0.92 m apart)
    scenario = load_scenario("swap4").with_settings(
        ["avoidance.safety_layer=true", "avoidance.safety_slide=true"]
    )
    m = run_metrics(simulate(scenario), scenario.controller.mpc.input_weight)
    assert m["reached"] and m["collisions"] == 0 and m["safety_intrusions"] == 0
    assert m["mean_path_length_m"] <= 7.3 and m["travel_time_s"] <= 10.0


def test_with_sampled_sharing_the_layer_still_knows_where_each_neighbour_is():
    """uniform sharing, stride 3: the layer makes every robot share index 1 too, so its
    cells are exact (with only 0, 3, 6, ... shared they shrank by up to v_max dt per
    robot, and the narrow passage took 35.0 s, 13.5 m per robot)."""
    scenario = load_scenario("narrow_passage").with_settings(
        ["avoidance.sharing=uniform", "avoidance.stride=3", "avoidance.safety_layer=true"]
    )
    scenario = scenario.with_overrides(horizon=40)
    log = simulate(scenario)
    m = run_metrics(log, scenario.controller.mpc.input_weight)
    assert m["reached"] and m["collisions"] == 0 and m["safety_intrusions"] == 0
    assert m["travel_time_s"] <= 13.0 and m["mean_path_length_m"] <= 7.2


def test_without_the_layer_the_same_kind_of_step_can_breach_the_distance():
    # two robots 0.85 m apart flying at each other: unlayered they end 0.45 m apart
    positions = np.array([[0.0, 0.0], [0.85, 0.0]])
    planned = np.array([[V_MAX, 0.0], [-V_MAX, 0.0]])
    after = positions + DT * planned
    assert np.hypot(*(after[0] - after[1])) < 2 * R_SAFETY
    layers = [SafetyLayer(i, R_SAFETY, DT, V_MAX) for i in range(2)]
    messages = _messages(positions, 3)
    flown = _fly(layers, positions, planned, messages, 3)
    after = positions + DT * flown
    assert np.hypot(*(after[0] - after[1])) == pytest.approx(2 * R_SAFETY, abs=1e-12)
    assert all(lay.interventions == 1 for lay in layers)


def test_a_step_inside_the_cell_is_returned_unchanged():
    normals, offsets = buffered_cell(np.zeros(2), np.array([[2.0, 0.0]]), np.zeros(1), R_SAFETY)
    v = np.array([0.3, 0.4])
    assert safe_step(np.zeros(2), v, normals, offsets, DT, V_MAX) is v


def test_an_old_sample_is_used_with_a_margin_of_v_max_dt_per_step():
    layer = SafetyLayer(0, R_SAFETY, DT, V_MAX)
    old = PlanMessage(1, 2, 0.4, np.array([0]), np.array([[1.0, 0.0]]))  # position sharing
    positions, margins, nexts = layer.neighbours([old], 5)
    np.testing.assert_array_equal(positions, [[1.0, 0.0]])
    np.testing.assert_allclose(margins, [3 * V_MAX * DT])
    assert np.isnan(nexts).all()  # no sample at the next step


@settings(max_examples=300, deadline=None)
@given(
    st.floats(-1.0, 1.0),
    st.floats(-1.0, 1.0),
    st.floats(0.0, 0.6),
    st.floats(0.0, 0.6),
    st.integers(0, 2**32 - 1),
)
def test_the_lens_bound_holds_every_point_both_disks_share(bx, by, ra, rb, seed):
    """Every point within ra of a and rb of b is in the bound's circle, which is no larger
    than the smaller disk."""
    a, b = np.zeros((1, 2)), np.array([[bx, by]])
    centre, radius = lens_bound(a, ra, b, rb)
    assert radius[0] <= min(ra, rb) + 2e-9 or np.hypot(bx, by) > ra + rb
    rng = np.random.default_rng(seed)
    # points inside and on both boundaries (where the farthest ones are)
    turn = np.linspace(-np.pi, np.pi, 3601)[:, None]
    ring = np.hstack([np.cos(turn), np.sin(turn)])
    points = np.vstack([rng.uniform(-1.0, 1.0, (4000, 2)) * ra, ra * ring, b[0] + rb * ring])
    inside = (np.hypot(*points.T) <= ra) & (np.hypot(*(points - b[0]).T) <= rb)
    assert np.all(np.hypot(*(points[inside] - centre[0]).T) <= radius[0])


@settings(max_examples=300, deadline=None)
@given(crowds(), st.integers(0, 2**32 - 1))
def test_the_layer_never_takes_a_robot_into_an_obstacles_keep_out(crowd, seed):
    """With obstacles near the crowd, every layered step ends outside every keep-out
    circle it started outside of, and no deeper into one it started inside; the pairs
    still end at least 2 r_safety apart."""
    positions, planned = crowd
    rng = np.random.default_rng(seed)
    centres = rng.uniform(positions.min(0) - 0.5, positions.max(0) + 0.5, (4, 2))
    keep_out = rng.uniform(0.2, 0.8, 4)
    layers = [SafetyLayer(i, R_SAFETY, DT, V_MAX, bias=0.2) for i in range(len(positions))]
    messages = _messages(positions, 3)
    for layer in layers:
        layer.velocity(positions[0], np.zeros(2), [], 0)  # past the first-step hold
    flown = np.array(
        [
            layer.velocity(p, v, messages, 3, obstacles=(centres, keep_out))
            for layer, p, v in zip(layers, positions, planned, strict=True)
        ]
    )
    after = positions + DT * flown
    before_gap = np.hypot(*(positions[:, None] - centres[None]).T).T - keep_out
    after_gap = np.hypot(*(after[:, None] - centres[None]).T).T - keep_out
    assert np.all(after_gap >= np.minimum(before_gap, 0.0) - 1e-9)
    i, j = np.triu_indices(len(positions), 1)
    assert np.all(np.hypot(*(after[i] - after[j]).T) >= 2 * R_SAFETY - 1e-9)


@pytest.mark.parametrize("horizon", [20, 40])
def test_in_a_gap_between_walls_the_higher_id_gives_way(horizon):
    """The narrow passage with the layer, sliding lines and the hold check: the walls in the
    cell and the give-way rule let both robots through without entering a keep-out zone
    (without the give-way rule both stay pinned in the gap and never reach)."""
    scenario = load_scenario("narrow_passage").with_settings(
        ["avoidance.safety_layer=true", "avoidance.safety_slide=true", "sqp.hold_check=true"]
    )
    scenario = scenario.with_overrides(horizon=horizon)
    m = run_metrics(simulate(scenario), scenario.controller.mpc.input_weight)
    assert m["reached"] and m["collisions"] == 0 and m["safety_intrusions"] == 0
    assert m["constraints"]["obstacle"]["violation_max_mm"] <= 1.0
    assert m["travel_time_s"] <= 15.0


def test_a_pinned_robot_backs_away_from_a_lower_id_between_walls():
    """Robot 1 in a gap, robot 0 ahead of it in the same gap: pinned, robot 1 backs away."""
    layer = SafetyLayer(1, R_SAFETY, DT, V_MAX)
    layer.velocity(np.zeros(2), np.zeros(2), [], 0)  # past the first-step hold
    me, other = np.array([0.0, 0.0]), np.array([2 * R_SAFETY + 0.001, 0.0])
    messages = _messages(np.stack([other, me]), 3)  # robot 0 at `other`, robot 1 at `me`
    walls = (np.array([[0.0, 1.2], [0.0, -1.2]]), np.array([1.1, 1.1]))
    flown = layer.velocity(me, np.array([V_MAX, 0.0]), messages, 3, obstacles=walls)
    assert flown[0] < -0.5 * V_MAX and abs(flown[1]) < 1e-9  # straight back, at speed
    assert layer.resolutions == 1


def test_a_robot_that_gives_way_keeps_backing_off_until_the_other_is_out_of_reach():
    """Once pinned, robot 1 goes on backing away from robot 0 at the next steps, even when
    its own plan is no longer cut (it plans to slow down), and stops when robot 0 is
    beyond reach."""
    layer = SafetyLayer(1, R_SAFETY, DT, V_MAX)
    layer.velocity(np.zeros(2), np.zeros(2), [], 0)
    walls = (np.array([[0.0, 1.2], [0.0, -1.2]]), np.array([1.1, 1.1]))
    me, other = np.array([0.0, 0.0]), np.array([2 * R_SAFETY + 0.001, 0.0])
    layer.velocity(
        me, np.array([V_MAX, 0.0]), _messages(np.stack([other, me]), 3), 3, obstacles=walls
    )
    me = me + np.array([-0.5 * V_MAX * DT, 0.0])
    slow = np.array([0.2 * V_MAX, 0.0])  # in the cell: without the rule it would be flown
    fresh = SafetyLayer(1, R_SAFETY, DT, V_MAX)
    fresh.velocity(np.zeros(2), np.zeros(2), [], 0)
    np.testing.assert_array_equal(
        fresh.velocity(me, slow, _messages(np.stack([other, me]), 4), 4, obstacles=walls), slow
    )
    flown = layer.velocity(me, slow, _messages(np.stack([other, me]), 4), 4, obstacles=walls)
    assert flown[0] < 0.0 and abs(flown[1]) < 1e-9
    far = np.array([layer.reach + 1.0, 0.0])
    flown = layer.velocity(me, slow, _messages(np.stack([far, me]), 5), 5, obstacles=walls)
    np.testing.assert_array_equal(flown, slow)


def test_under_noise_the_robot_that_gives_way_clears_the_gap():
    """The narrow passage at N = 40 under the largest noise (seed 5): robot 1 waits at the
    gap's exit, pinned at some steps only, and robot 0 in the gap turns back and forth.
    Giving way until robot 0 is out of reach clears it (42.8 s, 15.1 m per robot when robot
    1 gave way at the pinned steps only)."""
    scenario = load_scenario("narrow_passage").with_settings(
        ["avoidance.safety_layer=true", "avoidance.safety_slide=true", "sqp.hold_check=true"]
    )
    scenario = scenario.with_overrides(horizon=40)
    m = run_metrics(
        simulate(scenario, noise=ProcessNoise(2, 5)), scenario.controller.mpc.input_weight
    )
    assert m["reached"] and m["collisions"] == 0
    assert m["travel_time_s"] <= 20.0


def test_a_lower_id_at_my_own_position_gives_no_direction_to_back_away_along():
    """No NaN: robot 2 pinned by robot 1 ahead in a gap, robot 0 exactly where robot 2 is
    (no direction to back away from): robot 2 backs away from robot 1."""
    layer = SafetyLayer(2, R_SAFETY, DT, V_MAX)
    layer.velocity(np.zeros(2), np.zeros(2), [], 0)
    me, ahead = np.zeros(2), np.array([2 * R_SAFETY + 0.001, 0.0])
    messages = _messages(np.stack([me, ahead, me]), 3)
    walls = (np.array([[0.0, 1.2], [0.0, -1.2]]), np.array([1.1, 1.1]))
    flown = layer.velocity(me, np.array([V_MAX, 0.0]), messages, 3, obstacles=walls)
    assert np.all(np.isfinite(flown)) and flown[0] < -0.5 * V_MAX


def test_an_obstacle_tangent_faces_me_and_lets_me_stand_still():
    normals, offsets = obstacle_halfplanes(
        np.zeros(2), np.array([[1.0, 0.0], [5.0, 0.0]]), np.array([0.5, 0.5]), 0.6
    )
    np.testing.assert_allclose(normals, [[1.0, 0.0]])  # the far one is out of reach
    np.testing.assert_allclose(offsets, [0.5])  # x <= 0.5: the circle's nearest point


def test_a_neighbour_sharing_every_third_step_is_bounded_by_both_its_samples():
    """uniform3 sharing: at k the message of k - 1 has samples at k - 1 and k + 2. A
    neighbour flying straight at v_max is known exactly (margin 0 up to rounding); one
    standing still keeps v_max dt; anything between is in between."""
    layer = SafetyLayer(0, R_SAFETY, DT, V_MAX)
    step = V_MAX * DT
    straight = PlanMessage(1, 4, 0.8, np.array([0, 3]), np.array([[1.0, 0.0], [1.0 + 3 * step, 0]]))
    still = PlanMessage(2, 4, 0.8, np.array([0, 3]), np.array([[0.0, 2.0], [0.0, 2.0]]))
    slower = np.array([[2.0, 2.0], [2.0, 2.0 + 2.5 * step]])
    slow = PlanMessage(3, 4, 0.8, np.array([0, 3]), slower)
    positions, margins, _ = layer.neighbours([straight, still, slow], 5)
    np.testing.assert_allclose(positions[0], [1.0 + step, 0.0], atol=1e-12)
    np.testing.assert_allclose(margins[:2], [0.0, step], atol=1e-8)
    assert 0.0 < margins[2] < step


@pytest.mark.parametrize("name", ["safety_layer", "safety_hold", "safety_resolve", "safety_slide"])
def test_the_safety_switches_must_be_booleans(name):
    with pytest.raises(ConfigError, match=name):
        AvoidanceConfig(**{name: "yes"})


def test_circle_of_eight_with_the_layer_has_no_safety_intrusion():
    scenario = load_scenario("circle", robots=8)
    c = scenario.controller
    layered = replace(c, avoidance=replace(c.avoidance, safety_layer=True))
    assert isinstance(layered, ControllerConfig)
    log = simulate(replace(scenario, controller=layered))
    separation = separation_metrics(log)
    assert log.reached_step is not None
    assert separation["collisions"] == 0 and separation["safety_intrusions"] == 0


def test_the_biased_boundary_leaves_both_robots_where_they_stand_feasible():
    for d in (0.8, 0.81, 0.9, 2.0):
        here, there = np.zeros(2), np.array([d, 0.0])
        mine = buffered_cell(here, there[None], np.zeros(1), R_SAFETY, bias=0.4)
        theirs = buffered_cell(there, here[None], np.zeros(1), R_SAFETY, bias=0.4)
        assert mine[0] @ here <= mine[1][0] + 1e-12 and theirs[0] @ there <= theirs[1][0] + 1e-12
        np.testing.assert_array_equal(mine[0], -theirs[0])  # one common line


def test_before_anyone_is_heard_the_layer_stands_still_once():
    layer = SafetyLayer(0, R_SAFETY, DT, V_MAX)
    v = np.array([0.6, 0.0])
    np.testing.assert_array_equal(layer.velocity(np.zeros(2), v, [], 0), np.zeros(2))
    assert layer.interventions == 1
    assert layer.velocity(np.zeros(2), v, [], 1) is v  # a lone robot then flies on


def test_a_robot_without_neighbour_slots_does_not_hold_its_first_step():
    """``max_neighbours = 0`` (a scenario of one robot): nobody to wait for, so the first
    step flies; the layer still keeps obstacles' keep-out."""
    c = ControllerConfig()
    alone = replace(c, avoidance=replace(c.avoidance, max_neighbours=0))
    first = SQPController(alone, (3.0, 0.0, 0.0)).step(np.zeros(3), k=0)
    assert first.plan_states[1, 0] > 0.01
    held = SQPController(c, (3.0, 0.0, 0.0)).step(np.zeros(3), k=0)
    assert held.plan_states[1, :2] == pytest.approx([0.0, 0.0])
    assert SQPController(alone, (3.0, 0.0, 0.0)).safety is not None


def test_a_reset_controller_holds_its_first_step_again():
    # reset() starts a new run: nobody has been heard in it yet, so the hold applies again
    c = ControllerConfig()
    layered = replace(c, avoidance=replace(c.avoidance, safety_layer=True))
    controller = SQPController(layered, (3.0, 0.0, 0.0), robot_id=0)
    state = np.zeros(3)
    first = controller.step(state, k=0)
    assert first.plan_states[1, :2] == pytest.approx(state[:2])  # held: nobody heard yet
    moved = controller.step(state, k=1)
    assert np.hypot(*(moved.plan_states[1, :2] - state[:2])) > 0.0
    controller.reset()
    again = controller.step(state, k=0)
    assert again.plan_states[1, :2] == pytest.approx(state[:2])  # held again
    # the same plan (OSQP's own state, kept across the reset, moves it by rounding only)
    np.testing.assert_allclose(again.plan_states, first.plan_states, atol=1e-9)
    assert controller.safety.interventions == 1


@pytest.mark.parametrize("hold", [True, False])
def test_the_distance_holds_from_the_first_step_of_a_run(hold):
    # two robots 0.85 m apart heading at each other: at step 0 nobody has shared anything
    # yet, so without the layer's first-step hold (safety_hold = false) they come inside
    # 2 r_safety at once
    scenario = load_scenario("swap2")
    robots = (
        RobotSpec((0.0, 0.0, 0.0), (3.0, 0.05, 0.0)),
        RobotSpec((0.85, 0.0, np.pi), (-2.15, -0.05, np.pi)),
    )
    c = scenario.controller
    layered = replace(c, avoidance=replace(c.avoidance, safety_layer=True, safety_hold=hold))
    log = simulate(replace(scenario, robots=robots, controller=layered, duration=2.0))
    gaps = np.hypot(*(log.states[:, 0, :2] - log.states[:, 1, :2]).T)
    assert gaps[0] == pytest.approx(0.85)
    assert (gaps.min() >= 2 * c.robot.safety_radius - 1e-9) == hold


def _wedge():
    """Robot 53 of random 64, instance 9, at step 95 of the layered run: 61 exactly
    2 r_safety away across its way to its goal (that pair's bias capped to 0), 37 parked
    at its goal 0.816 m away (its biased boundary through 53 too). The cell's corner is at
    53; the planned step, to the goal, projects onto 53 itself."""
    unit = lambda a: np.array(a) / np.hypot(*a)  # noqa: E731
    me = np.zeros(2)
    others = np.array([0.8 * unit([0.49, -0.872]), 0.816 * unit([-0.773, 0.634])])
    planned = V_MAX * unit([-0.515, -0.857])
    return me, others, planned


def test_a_robot_pinned_in_its_cells_corner_is_moved_along_the_edge_on_its_right():
    me, others, planned = _wedge()
    normals, offsets = buffered_cell(me, others, np.zeros(2), R_SAFETY, bias=0.2)
    np.testing.assert_allclose(offsets - normals @ me, 0.0, atol=1e-12)  # a corner at me
    assert np.hypot(*safe_step(me, planned, normals, offsets, DT, V_MAX)) < 1e-9  # pinned
    messages = _messages(np.vstack([me, others]), 7)[1:]  # what 61 and 37 shared
    layer = SafetyLayer(0, R_SAFETY, DT, V_MAX, bias=0.2)
    flown = layer.velocity(me, planned, messages, 7)
    speed = np.hypot(*flown)
    assert 0.5 * V_MAX <= speed <= V_MAX + 1e-12  # it moves, at most v_max
    assert np.all(normals @ (me + DT * flown) <= offsets + 1e-12)  # inside its cell
    assert layer.resolutions == 1 and layer.interventions == 1
    # the first direction clockwise from the planned one that the cell lets it fly: along
    # 37's boundary (the edge on its right when it turns away from 61)
    np.testing.assert_allclose(normals[1] @ flown, 0.0, atol=1e-12)
    np.testing.assert_array_equal(flown, right_hand_step(me, planned, normals, offsets, DT, V_MAX))
    still = SafetyLayer(0, R_SAFETY, DT, V_MAX, bias=0.2, resolve=False)  # the old layer
    assert np.hypot(*still.velocity(me, planned, messages, 7)) < 1e-9


def _right_hand_one_by_one(position, velocity, normals, offsets, dt, v_max, least=0.5, turns=36):
    """The right-hand rule as it was first written: ``safe_step`` direction by direction."""
    speed = min(float(np.hypot(velocity[0], velocity[1])), v_max)
    heading = np.arctan2(velocity[1], velocity[0]) - 2.0 * np.pi * np.arange(turns) / turns
    best, best_length = np.zeros(2), 0.0
    for angle in heading:
        v = speed * np.array([np.cos(angle), np.sin(angle)])
        step = safe_step(position, v, normals, offsets, dt, v_max)
        length = float(np.hypot(step[0], step[1]))
        if length >= least * speed:
            return step
        if length > best_length:
            best, best_length = step, length
    return best


# numpy's wheels for x86-64 Linux: the stacked matmul rounds each row as the row's own
# product (elsewhere another BLAS may not, and the two agree to rounding)
_SAME_BLAS = platform.machine() == "x86_64" and platform.system() == "Linux"


@settings(max_examples=300, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.integers(1, 8),
    st.floats(0.05, 1.0),
    st.booleans(),
)
def test_the_right_hand_rule_flies_what_safe_step_gives_direction_by_direction(
    seed, faces, speed, pinned
):
    """All directions at once (``_safe_steps``) give the step the one-by-one rule gives:
    bit for bit, in cells around me, some with a corner at my position (pinned)."""
    rng = np.random.default_rng(seed)
    me = rng.uniform(-2.0, 2.0, 2)
    angles = rng.uniform(-np.pi, np.pi, faces)
    normals = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    gaps = rng.uniform(0.0, 0.3, faces)
    if pinned:
        gaps[: min(2, faces)] = 0.0  # faces through my position
    offsets = normals @ me + gaps
    heading = rng.uniform(-np.pi, np.pi)
    planned = speed * np.array([np.cos(heading), np.sin(heading)])
    flown = right_hand_step(me, planned, normals, offsets, DT, V_MAX)
    expected = _right_hand_one_by_one(me, planned, normals, offsets, DT, V_MAX)
    if _SAME_BLAS:
        np.testing.assert_array_equal(flown, expected)
    else:
        np.testing.assert_allclose(flown, expected, rtol=0.0, atol=1e-12)


def test_the_resolution_keeps_the_distance_when_every_robot_of_the_wedge_steps():
    # 53, 61 and 37 as above, all layered, one synchronous step: 61 flies straight at 53
    # (its face through it), 37 parks; 53 and 61 are both pinned
    me, others, planned = _wedge()
    positions = np.vstack([me, others])
    toward = np.array([planned, -V_MAX * others[0] / np.hypot(*others[0]), np.zeros(2)])
    layers = [SafetyLayer(i, R_SAFETY, DT, V_MAX, bias=0.2) for i in range(3)]
    flown = _fly(layers, positions, toward, _messages(positions, 7), 7)
    assert [lay.resolutions for lay in layers] == [1, 1, 0]
    after = positions + DT * flown
    gaps = np.hypot(*(after[:, None] - after[None]).transpose(2, 0, 1))
    assert gaps[np.triu_indices(3, 1)].min() >= 2 * R_SAFETY - 1e-9


def test_touching_crowds_exercise_the_resolution():
    # the property test's touching crowds do pin robots, so it covers the right-hand rule
    rng = np.random.default_rng(5)
    resolutions = 0
    for _ in range(40):
        positions = _crowd(rng, 8, touching=True)
        planned = V_MAX * (positions.mean(axis=0) - positions)  # everyone to the middle
        layers = [SafetyLayer(i, R_SAFETY, DT, V_MAX, 0.2) for i in range(len(positions))]
        flown = _fly(layers, positions, planned, _messages(positions, 3), 3)
        after = positions + DT * flown
        gaps = np.hypot(*(after[:, None] - after[None]).transpose(2, 0, 1))
        gaps[np.diag_indices(len(after))] = np.inf
        assert gaps.min() >= 2 * R_SAFETY - 1e-9
        resolutions += sum(lay.resolutions for lay in layers)
    assert resolutions > 0


def test_the_reference_controller_flies_the_layered_step_too():
    """Two nonlinear reference controllers head-on, 0.9 m apart, goals behind each other:
    with the layer (the default) both stand still at the first step (nobody heard yet),
    then each flown step keeps the pair 2 r_safety apart, and each plan starts with the
    step flown."""
    cfg = ControllerConfig()
    a = ReferenceController(cfg, (2.0, 0.0, 0.0), 0)
    b = ReferenceController(cfg, (-2.0, 0.0, np.pi), 1)
    qa, qb = np.array([-0.45, 0.0, 0.0]), np.array([0.45, 0.0, np.pi])
    ra, rb = a.step(qa, k=0), b.step(qb, k=0)
    assert ra.command[0] == 0.0 and rb.command[0] == 0.0
    for k in range(1, 5):
        sent = [a._sent, b._sent]
        ra, rb = a.step(qa, (), sent, k), b.step(qb, (), sent, k)
        qa, qb = a.model.step(qa, ra.command), b.model.step(qb, rb.command)
        assert np.hypot(*(qa[:2] - qb[:2])) >= 2 * R_SAFETY - 1e-9
        np.testing.assert_allclose(ra.plan_states[1], qa, atol=1e-12)
        np.testing.assert_allclose(rb.plan_states[1], qb, atol=1e-12)
    assert a.safety.interventions + b.safety.interventions > 2


def test_messages_of_robots_with_different_state_sizes_are_gathered_together():
    """One message group (same step and indices) may mix nx = 3 and nx = 2 senders: the
    layer reads their positions only."""
    indices = np.array([0, 1, 2])
    polar = PlanMessage(1, 3, 0.6, indices, np.arange(9.0).reshape(3, 3))
    point = PlanMessage(2, 3, 0.6, indices, np.arange(6.0).reshape(3, 2) + 5.0)
    positions, margins, following, senders = SafetyLayer(0, R_SAFETY, DT, V_MAX)._gather(
        [polar, point], 4
    )
    np.testing.assert_array_equal(positions, [[3.0, 4.0], [7.0, 8.0]])
    np.testing.assert_array_equal(margins, [0.0, 0.0])
    np.testing.assert_array_equal(following, [[6.0, 7.0], [9.0, 10.0]])
    np.testing.assert_array_equal(senders, [1, 2])


def test_a_safety_margin_widens_every_cell_line_by_it():
    """``avoidance.safety_margin``: the QP's robot rows and the layer's lines keep
    r_safety + margin from both robots, so a noise-free synchronous step keeps every pair
    2 (r_safety + margin) apart."""
    from sqp_formation.terms import ObstacleHalfPlanes, RobotHalfPlanes

    base = ControllerConfig()
    wider = replace(base, avoidance=replace(base.avoidance, safety_margin=0.1))
    r = base.robot.safety_radius
    assert base.robot_keep_out == r and wider.robot_keep_out == r + 0.1
    assert SafetyLayer.from_config(base, 0).safety_radius == r
    assert SafetyLayer.from_config(wider, 0).safety_radius == r + 0.1
    # the QP plans with the same distance between robots; obstacles keep r_safety
    terms = {type(t): t for t in SQPController(wider, (1.0, 0.0, 0.0)).terms}
    assert terms[RobotHalfPlanes].keep_out == r + 0.1
    assert terms[ObstacleHalfPlanes].keep_out == r
    rng = np.random.default_rng(3)
    for _ in range(50):
        positions = _crowd(rng, 6) * (1.0 + 0.1 / R_SAFETY)  # 2 (r + margin) apart
        angles = rng.uniform(-np.pi, np.pi, len(positions))
        planned = V_MAX * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        layers = [SafetyLayer(i, R_SAFETY + 0.1, DT, V_MAX, 0.2) for i in range(len(positions))]
        after = positions + DT * _fly(layers, positions, planned, _messages(positions, 7), 7)
        gaps = np.hypot(*(after[:, None] - after[None]).transpose(2, 0, 1))
        gaps[np.diag_indices(len(after))] = np.inf
        assert gaps.min() >= 2 * (R_SAFETY + 0.1) - 1e-9


def test_a_negative_safety_margin_is_refused():
    with pytest.raises(ConfigError, match="safety_margin"):
        AvoidanceConfig(safety_margin=-0.01)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(25, 60),
    st.integers(0, 2**32 - 1),
    st.booleans(),
)
def test_a_cell_of_many_faces_projects_through_its_ring_as_through_every_corner(
    faces, seed, outside
):
    """Above ``DIRECT_FACES`` faces the steps are projected through the faces and vertices
    near a point of the cell (``bvc.project_into_large_cell``): the same steps as through
    every face and every pair's corner, with that point the robot where it is in its cell
    (to 1e-12) and an LP's where it is outside (to 1e-9)."""
    from sqp_formation import safety
    from sqp_formation.bvc import project_into_cells

    rng = np.random.default_rng(seed)
    angles = rng.uniform(-np.pi, np.pi, faces)
    normals = np.column_stack([np.cos(angles), np.sin(angles)])
    centre = rng.uniform(-1.0, 1.0, 2)
    offsets = normals @ centre + rng.uniform(0.0, 0.3, faces)  # the centre is in the cell
    position = centre.copy()
    if outside:  # the robot beyond face 0 (noise, or a neighbour closer than 2 r_safety)
        position += normals[0] * (offsets[0] - normals[0] @ centre + rng.uniform(0.001, 0.1))
    assert np.all(normals @ position <= offsets) != outside
    targets = position + rng.uniform(-0.3, 0.3, (36, 2))
    ring = safety._projected_steps(position, targets, normals, offsets, 0.1, 1.0)
    direct = safety._scaled_back(project_into_cells(targets, normals, offsets) - position, 0.1, 1.0)
    np.testing.assert_allclose(ring, direct, rtol=0.0, atol=1e-9 if outside else 1e-12)


def test_a_robot_penned_in_by_many_posts_steps_in_bounded_memory():
    """200 posts around the robot, all within one step's reach: the right-hand rule's
    projection through every pair's corner allocated 2.3 GB (and 134 GiB at 1000 posts);
    through the cell's ring it stays small, with the same bounded command."""
    import tracemalloc

    from sqp_formation.obstacles import Obstacle

    ctl = SQPController(ControllerConfig(), (5.0, 0.0, 0.0))
    angles = np.linspace(-np.pi, np.pi, 200, endpoint=False)
    posts = [Obstacle((0.43 * np.cos(a), 0.43 * np.sin(a)), 0.02) for a in angles]
    q = np.zeros(3)
    tracemalloc.start()
    try:
        for _ in range(3):
            result = ctl.step(q, posts)
            assert np.all(np.isfinite(result.command))
            assert np.all(result.command >= ctl.u_min) and np.all(result.command <= ctl.u_max)
            q = ctl.model.step(q, result.command)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert ctl.safety.resolutions >= 1  # the right-hand rule ran
    assert peak < 100e6, f"peak {peak / 1e6:.0f} MB"


def test_a_robot_outside_its_cell_of_many_faces_steps_in_bounded_memory():
    """200 posts 0.55 m around the robot (each within one step's reach: a face) and a
    neighbour 0.78 m away, closer than 2 r_safety: the robot is 1 cm outside its own cell,
    pinned, and the right-hand rule's 36 targets through every pair's corner allocated
    2.3 GB. Through an LP's point of the cell and its ring it stays small, and the step
    ends in the cell."""
    import tracemalloc

    layer = SafetyLayer(0, R_SAFETY, DT, V_MAX)
    angles = np.linspace(-np.pi, np.pi, 200, endpoint=False)
    centres = 0.55 * np.column_stack([np.cos(angles), np.sin(angles)])
    keep_out = np.full(200, 0.42)
    position, neighbour = np.zeros(2), np.array([0.78, 0.0])
    normals, offsets = buffered_cell(position, neighbour[None], np.zeros(1), R_SAFETY)
    walls = obstacle_halfplanes(position, centres, keep_out, V_MAX * DT)
    normals, offsets = np.vstack([normals, walls[0]]), np.concatenate([offsets, walls[1]])
    assert normals.shape[0] == 201 and not np.all(normals @ position <= offsets)
    tracemalloc.start()
    try:
        for k in range(1, 4):
            shared = np.stack([neighbour, neighbour])
            messages = [PlanMessage(1, k - 1, (k - 1) * DT, np.array([0, 1]), shared)]
            v = layer.velocity(
                position, np.array([V_MAX, 0.0]), messages, k, None, (centres, keep_out)
            )
            assert np.all(np.isfinite(v)) and np.hypot(*v) <= V_MAX * (1 + 1e-12)
            assert (normals @ (position + DT * v) - offsets).max() <= 1e-9
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert layer.resolutions == 3  # pinned every time: the right-hand rule ran
    assert peak < 100e6, f"peak {peak / 1e6:.0f} MB"

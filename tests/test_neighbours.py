"""Reciprocal avoidance: the buffered split and the distributed closed loop."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from linearize import buffered_halfplanes
from sims.metrics import run_metrics
from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation import (
    ControllerConfig,
    Relaxation,
    RelaxationConfig,
    SolverConfig,
    SQPController,
)

coord = st.floats(-3, 3, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(coord, coord, coord, coord), min_size=1, max_size=20),
    st.floats(-0.5, 0.5),
    st.booleans(),
)
def test_buffered_split_is_exactly_antisymmetric(points, bias, first):
    a = np.array([[p[0], p[1]] for p in points])[None]
    b = np.array([[p[2], p[3]] for p in points])[None]
    tie = np.array([[[1.0, 0.0]]])
    mine = buffered_halfplanes(a, b, 0.4, tie, True, np.array([first]), bias)
    theirs = buffered_halfplanes(b, a, 0.4, -tie, True, np.array([not first]), bias)
    np.testing.assert_array_equal(mine.normal, -theirs.normal)
    # the two half-planes share one line: offsets differ by exactly 2 keep_out
    np.testing.assert_allclose(mine.offset + theirs.offset, 0.8, atol=1e-12)
    # any pair of points satisfying both is 2 keep_out apart
    n = mine.normal
    p_a = a + 0.0
    p_b = b + 0.0
    ok = (np.einsum("knd,knd->kn", n, p_a) >= mine.offset) & (
        np.einsum("knd,knd->kn", -n, p_b) >= theirs.offset
    )
    assert np.all(np.linalg.norm(p_a - p_b, axis=-1)[ok] >= 0.8 - 1e-9)


HARD_TIGHT = ControllerConfig(
    relaxation=RelaxationConfig(robot=Relaxation("hard")),
    solver=SolverConfig(eps_abs=1e-6, eps_rel=1e-6, max_iter=20000, residual_tolerance=1e-4),
)


small = st.floats(-0.5, 0.5, allow_nan=False)


@settings(max_examples=25, deadline=None)
@given(
    st.tuples(coord, coord, st.floats(-np.pi, np.pi)),
    st.tuples(coord, coord, st.floats(-np.pi, np.pi)),
    st.tuples(small, small),
    st.tuples(small, small),
)
def test_buffered_pair_solving_together_stays_apart(start_a, start_b, off_a, off_b):
    """Two robots that swap places (so they must interact), from random placements."""
    a, b = np.array(start_a), np.array(start_b)
    if np.hypot(*(a[:2] - b[:2])) < 1.5:
        return  # start well outside each other's safety circle
    goal_a = (b[0] + off_a[0], b[1] + off_a[1], 0.0)
    goal_b = (a[0] + off_b[0], a[1] + off_b[1], 0.0)
    ctl_a = SQPController(HARD_TIGHT, goal_a, robot_id=0)
    ctl_b = SQPController(HARD_TIGHT, goal_b, robot_id=1)
    messages = []
    checked = 0
    for k in range(25):
        ra = ctl_a.step(a, (), messages, k)
        rb = ctl_b.step(b, (), messages, k)
        messages = [ra.message, rb.message]
        if ra.used_fallback or rb.used_fallback or k == 0:
            a, b = ctl_a.model.step(a, ra.command), ctl_b.model.step(b, rb.command)
            continue
        both = ctl_a._last_robot_terms.active[0] & ctl_b._last_robot_terms.active[0]
        gap = np.linalg.norm(ra.plan_states[1:, :2] - rb.plan_states[1:, :2], axis=1)
        assert np.all(gap[both] >= 0.8 - 1e-3), (k, gap[both].min())
        checked += int(both.sum())
        a, b = ctl_a.model.step(a, ra.command), ctl_b.model.step(b, rb.command)
    assert checked > 0  # the pair was constrained at some steps


@pytest.mark.parametrize("name", ["swap2", "swap4", "narrow_passage"])
@pytest.mark.parametrize("sharing", ["full", "exponential"])
def test_scenarios_reach_without_collisions_or_intrusions(name, sharing):
    scenario = load_scenario(name).with_overrides(sharing=sharing)
    m = run_metrics(simulate(scenario), scenario.controller.mpc.input_weight)
    assert m["reached"], m
    assert m["collisions"] == 0 and m["safety_intrusions"] == 0
    assert m["fallbacks"] == 0


def test_swap4_exponential_beats_the_thesis_path_and_time():
    scenario = load_scenario("swap4").with_overrides(sharing="exponential", rate=2, horizon=20)
    m = run_metrics(simulate(scenario), scenario.controller.mpc.input_weight)
    assert m["mean_path_length_m"] <= 7.4 and m["travel_time_s"] <= 12.0


def test_the_collision_checker_sees_collisions_without_avoidance():
    scenario = load_scenario("swap4").with_overrides(mode="off")
    m = run_metrics(simulate(scenario), scenario.controller.mpc.input_weight)
    assert m["collisions"] > 0 and m["min_separation_m"] < 0.16


@pytest.mark.parametrize(
    ("sharing", "horizon", "packages"),
    [
        ("exponential", 20, 6),
        ("exponential", 40, 7),
        ("exponential", 70, 8),
        ("full", 20, 21),
        ("position", 20, 2),  # the position and, for the safety layer, the next one
    ],
)
def test_message_sizes_in_a_run(sharing, horizon, packages):
    scenario = load_scenario("swap2").with_overrides(sharing=sharing, horizon=horizon)
    from dataclasses import replace

    log = simulate(replace(scenario, duration=0.6))
    assert log.shared_packages == packages
    assert log.message_bytes == 22 + 2 * packages + 8 * packages * 3


def test_noise_runs_are_seeded_and_reproducible():
    from sims.noise import ProcessNoise

    scenario = load_scenario("swap2")
    a = simulate(scenario, noise=ProcessNoise(1, 7))
    b = simulate(scenario, noise=ProcessNoise(1, 7))
    c = simulate(scenario, noise=ProcessNoise(1, 8))
    np.testing.assert_array_equal(a.states, b.states)
    assert not np.array_equal(a.states, c.states)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["swap2", "swap4", "narrow_passage"])
@pytest.mark.parametrize("sharing", ["full", "exponential"])
@pytest.mark.parametrize("level", [1, 2])
def test_noisy_monte_carlo_has_no_collisions(name, sharing, level):
    from sims.noise import ProcessNoise

    scenario = load_scenario(name).with_overrides(sharing=sharing)
    for seed in range(20):
        log = simulate(scenario, noise=ProcessNoise(level, seed))
        m = run_metrics(log, scenario.controller.mpc.input_weight)
        assert m["collisions"] == 0, (seed, m["min_separation_m"])


def _three_in_a_row(give_way: float, max_neighbours: int = 4):
    """Robots 0, 1, 2 one metre apart on the x axis, each bound for the far end; robot 1's
    controller and the messages all three sent at step 0."""
    from sqp_formation.config import AvoidanceConfig

    cfg = ControllerConfig(
        avoidance=AvoidanceConfig(sharing="full", give_way=give_way, max_neighbours=max_neighbours)
    )
    starts = [np.array([x, 0.0, 0.0]) for x in (0.0, 1.0, 2.0)]
    goals = [(3.0, 0.5, 0.0), (-1.0, 0.0, 0.0), (-1.0, -0.5, 0.0)]
    ctls = [SQPController(cfg, g, robot_id=i) for i, g in enumerate(goals)]
    messages = [c.step(s, (), [], 0).message for c, s in zip(ctls, starts, strict=True)]
    return ctls[1], starts[1], messages


def test_give_way_discounts_my_slack_against_a_neighbour_that_gives_way_to_me():
    ctl, state, messages = _three_in_a_row(give_way=3.0)
    robots = ctl.subproblem(state, (), messages, 1).halfplanes["robot"]
    assert robots.active[:2].any(axis=1).all()  # both neighbours constrain robot 1
    # slot 0 holds robot 0 (a lower id: it goes first), slot 1 robot 2 (it gives way)
    np.testing.assert_array_equal(robots.price[0], 1.0)
    np.testing.assert_allclose(robots.price[1], 1.0 / 3.0)
    np.testing.assert_array_equal(robots.price[2:], 1.0)  # empty slots
    sub = ctl.subproblem(state, (), messages, 1)
    ctl.qp.write(sub)
    slack = ctl.qp.blocks["robot"].slack
    price = sub.halfplanes["robot"].price
    np.testing.assert_allclose(ctl.qp.q[slack], ctl.qp.q_base[slack] * price)
    # at 1 the half-planes carry no price and q keeps its base weights
    ctl1, _, messages1 = _three_in_a_row(give_way=1.0)
    sub1 = ctl1.subproblem(state, (), messages1, 1)
    assert sub1.halfplanes["robot"].price is None
    ctl1.qp.write(sub1)
    np.testing.assert_array_equal(ctl1.qp.q[slack], ctl1.qp.q_base[slack])


def test_give_way_follows_the_neighbour_each_slot_holds():
    # one slot for two neighbours: at every step it goes to the nearer plan, and the price
    # is that neighbour's
    ctl, state, messages = _three_in_a_row(give_way=5.0, max_neighbours=1)
    sub = ctl.subproblem(state, (), messages, 1)
    robots = sub.halfplanes["robot"]
    from sqp_formation.neighbours import gather_neighbours

    plans = gather_neighbours(ctl.config.avoidance, 1, state, ctl._sent, messages, 1, 20)
    assert list(plans.ids) == [0, 2]
    gap = np.linalg.norm(plans.mine[None] - plans.positions, axis=-1)  # (2, N)
    nearer_is_0 = gap[0] < gap[1]
    assert nearer_is_0.any() and not nearer_is_0.all()  # the slot changes hands
    on = robots.active[0]  # an inactive row's slack is pinned to 0: its price is moot
    assert on.sum() >= 15
    np.testing.assert_array_equal(robots.price[0][on], np.where(nearer_is_0, 1.0, 0.2)[on])


def test_give_way_is_the_references_pricing_too():
    from sqp_formation.reference import ReferenceController, _build_rows

    ctl, state, messages = _three_in_a_row(give_way=3.0)
    ref = ReferenceController(ctl.config, ctl.goal, robot_id=1)
    problem = ref.problem(state, (), messages, 1)
    rows = _build_rows(ctl.config, problem, state, 3)
    assert ctl.config.mpc.map_bounds is None  # every linear row is a robot half-plane
    assert rows.l_slack.size >= 10 and np.all(rows.l_slack >= 0)
    robots = problem.robots
    expected = []
    for stage, normal in zip(rows.l_stage, rows.l_normal, strict=True):
        # the row's slot: the active half-plane at that step with the row's normal
        match = robots.active[:, stage] & np.all(robots.normal[:, stage] == normal, axis=1)
        assert match.sum() == 1
        expected.append(robots.price[np.argmax(match), stage])
    l1 = ctl.config.relaxation.robot.l1_weight
    np.testing.assert_allclose(rows.l1[rows.l_slack], l1 * np.array(expected))
    assert {1.0, 1.0 / 3.0} <= set(expected)  # rows against both neighbours are in the problem


def test_give_way_must_be_positive():
    from sqp_formation import ConfigError
    from sqp_formation.config import AvoidanceConfig

    with pytest.raises(ConfigError, match="give_way"):
        AvoidanceConfig(give_way=0.0)


@pytest.mark.parametrize(
    ("horizon", "give_way", "collides"),
    [(40, 1.0, True), (70, 1.0, True), (40, 3.0, False), (60, 3.0, False), (70, 3.0, False)],
)
def test_give_way_resolves_the_four_way_crossing(horizon, give_way, collides):
    # the seed-29 crossing with the defaults' refinement. At one price for every row,
    # robots 0 and 2 both spend slack on their common line (at N = 40 robot 2 plans up to
    # 1.3 m into robot 0's side, robot 0 0.36 m into robot 2's) until the two touch; the
    # pair's guarantee needs one of them to keep it. With the slack against a neighbour
    # that gives way (a higher id) 3 times cheaper, the crossing resolves early
    from sims.noise import ProcessNoise

    settings = (
        "solver.refine_eps_rel=2e-4",
        "sqp.crawl_cone=true",
        "sqp.rest_damping=50",
        "formation.damping=100",
        f"avoidance.give_way={give_way}",
        # the QP's own avoidance: the safety layer (a default) keeps the pair apart anyway
        "avoidance.safety_layer=false",
        "sqp.hold_check=false",
    )
    scenario = load_scenario("swap4").with_overrides(horizon=horizon, sharing="full")
    scenario = scenario.with_settings(settings)
    log = simulate(scenario, noise=ProcessNoise(2, 29))
    m = run_metrics(log, scenario.controller.mpc.input_weight)
    assert (m["collisions"] > 0) is collides, m["min_separation_m"]
    if not collides:
        assert m["reached"] and m["min_separation_m"] > 0.5

"""The asynchronous runtime on the in-process transport (virtual clock): alignment by time
stamps, stale drop, silent neighbours as obstacles, faults, failed steps, deadline misses."""

import logging
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sims.scenario import load_scenario
from sims.world import make_controller, random_phases, run_virtual
from sqp_formation.messages import PlanMessage
from sqp_formation.runtime.agent import Agent, AgentConfig, real_time_config
from sqp_formation.runtime.align import retime
from sqp_formation.runtime.faults import FaultConfig
from sqp_formation.runtime.transport import Inbox, InProcessNetwork, key_matches
from sqp_formation.runtime.wire import CommandMessage, StateMessage, topic
from tests import processes

EXE = shutil.which("sqp-formation") or str(Path(sys.executable).with_name("sqp-formation"))


def _line_plan(sender, step, stamp, dt, indices, velocity=(0.5, -0.25), origin=(1.0, 2.0)):
    """A plan moving at a constant velocity: q(n) = origin + velocity * n dt, heading 0.3."""
    n = np.asarray(indices)
    xy = np.asarray(origin) + np.outer(n * dt, velocity)
    states = np.column_stack([xy, np.full(n.size, 0.3)])
    return PlanMessage(sender, step, stamp, n, states)


def test_wire_round_trip_and_topics():
    s = StateMessage(3, 12.5, np.array([1.0, -2.0, 0.5]))
    back = StateMessage.from_bytes(s.to_bytes())
    assert (back.robot, back.stamp) == (3, 12.5)
    assert np.array_equal(back.state, s.state)
    c = CommandMessage.from_bytes(CommandMessage(1, 2.0, np.array([0.3, 0.1, -0.2])).to_bytes())
    assert np.array_equal(c.command, [0.3, 0.1, -0.2])
    with pytest.raises(ValueError, match="bad magic"):
        CommandMessage.from_bytes(s.to_bytes())
    assert topic("sw", "plan", 4) == "sqp/sw/plan/4"
    assert key_matches("sqp/sw/*/4", "sqp/sw/plan/4")
    assert key_matches("sqp/**", "sqp/sw/plan/4")
    assert not key_matches("sqp/sw/cmd/*", "sqp/sw/plan/4")


@pytest.mark.parametrize("interpolate", [True, False])
def test_retime_aligns_a_plan_by_its_time_stamp(interpolate):
    dt, N = 0.2, 20
    plan = _line_plan(1, 50, 10.0, dt, np.arange(N + 1))  # made at the sender's t = 10.0
    now = 10.13  # my step 7 happens 0.13 s after the sender's step
    out = retime(plan, now, 7, dt, N, interpolate)
    assert out.step == 7 and out.time == 10.0
    expected = np.array([1.0, 2.0]) + np.outer(0.13 + out.indices * dt, [0.5, -0.25])
    np.testing.assert_allclose(out.states[:, :2], expected, atol=1e-12)
    np.testing.assert_allclose(out.states[:, 2], 0.3)
    # interpolated: every row inside the sender's span (it ends 0.13 s earlier than mine)
    if interpolate:
        assert out.indices.tolist() == list(range(N))


def test_retime_of_a_sampled_plan_keeps_the_package_count():
    dt, N = 0.2, 20
    indices = np.array([0, 1, 2, 4, 8, 16])
    plan = _line_plan(2, 9, 5.0, dt, indices)
    out = retime(plan, 5.21, 3, dt, N, interpolate=False)
    assert out.indices.tolist() == [0, 1, 3, 7, 15]  # n = i - 1.05 rounded, n >= 0
    expected = np.array([1.0, 2.0]) + np.outer(0.21 + out.indices * dt, [0.5, -0.25])
    np.testing.assert_allclose(out.states[:, :2], expected, atol=1e-12)


def _agent_with_neighbour(max_age=1.0, settings=()):
    scenario = load_scenario("swap2").with_settings(list(settings))
    net = InProcessNetwork()
    ep = net.endpoint("agent/0")
    agent = Agent(
        make_controller(scenario, 0), ep, 0, "t", [1], AgentConfig(max_message_age=max_age)
    )
    other = net.endpoint("agent/1")
    return scenario, net, agent, other


def test_stale_plans_are_dropped_and_a_silent_neighbour_is_an_inflated_obstacle():
    scenario, net, agent, other = _agent_with_neighbour(max_age=1.0)
    cfg = scenario.controller
    plan = _line_plan(1, 0, 0.0, cfg.mpc.dt, np.arange(cfg.mpc.horizon + 1))
    other.publish(topic("t", "plan", 1), plan.to_bytes())
    dt = cfg.mpc.dt
    net.advance(0.1)
    fresh, silent = agent.gather(0.1, 0)  # young: followed over my whole horizon
    assert len(fresh) == 1 and not silent
    line = np.array([1.0, 2.0]) + np.outer(0.1 + fresh[0].indices * dt, [0.5, -0.25])
    np.testing.assert_allclose(fresh[0].states[:, :2], line, atol=1e-12)
    net.advance(0.4)
    fresh, silent = agent.gather(0.4, 2)  # older than hold - period: it stops at 0.5 s
    assert len(fresh) == 1 and len(silent) == 1
    # overdue, it may be dead: its coasting stop (last command for the 0.5 s watchdog)
    # is an obstacle of radius r_safety
    coast = np.array([1.0, 2.0]) + 0.5 * np.array([0.5, -0.25])
    np.testing.assert_allclose(silent[0].position, coast, atol=1e-12)
    assert silent[0].radius == cfg.robot.safety_radius
    assert agent.stats.overdue_steps == 1 and agent.stats.stale_dropped == 0
    held = np.array([1.0, 2.0]) + 0.5 * np.array([0.5, -0.25])
    np.testing.assert_allclose(fresh[0].states[0, :2], [1.2, 1.9], atol=1e-12)
    np.testing.assert_allclose(fresh[0].states[1:, :2], np.tile(held, (cfg.mpc.horizon, 1)))
    assert agent.stats.message_ages == pytest.approx([0.1, 0.4])
    net.advance(1.5)
    fresh, silent = agent.gather(1.5, 7)
    assert not fresh and len(silent) == 1
    assert agent.stats.stale_dropped == 1
    ob = silent[0]
    np.testing.assert_allclose(ob.position, held)  # where its plan stops it
    inflation = min(cfg.mpc.v_max * 1.5, agent.config.silent_inflation_cap)
    assert ob.radius == pytest.approx(cfg.robot.safety_radius + inflation)
    # an older plan arriving late does not replace the newer one
    other.publish(topic("t", "plan", 1), _line_plan(1, 0, -1.0, 0.2, [0]).to_bytes())
    agent.gather(1.5, 7)
    assert agent.heard[1].stamp == 0.0


def test_a_step_that_starts_late_uses_a_plan_stamped_after_its_scheduled_time():
    """The future-stamp check compares a plan's stamp with my clock as I read the plans,
    not with the step's scheduled time: a step scheduled at 0.4 s that starts at 1.0 s (a
    loaded machine) reads a correct plan stamped at 1.0 s, and uses it (before, refused)."""
    scenario, net, agent, other = _agent_with_neighbour()
    cfg = scenario.controller
    net.advance(1.0)
    plan = _line_plan(1, 5, 1.0, cfg.mpc.dt, np.arange(cfg.mpc.horizon + 1))
    other.publish(topic("t", "plan", 1), plan.to_bytes())
    fresh, silent = agent.gather(0.4, 2)
    assert agent.heard[1].stamp == 1.0
    assert len(fresh) == 1 and not silent


def test_future_stamped_plans_are_logged_when_their_refusal_starts_and_ends(caplog):
    """Refused at every step while they last, they are logged once as the refusals start
    and once as they end, with the count (before: a line every period)."""
    scenario, net, agent, other = _agent_with_neighbour()
    cfg = scenario.controller
    dt, rows = cfg.mpc.dt, np.arange(cfg.mpc.horizon + 1)
    key = topic("t", "plan", 1)
    ahead = [100.0] * 5 + [0.0] * 3 + [100.0] * 2  # seconds the stamps are ahead of my clock
    with caplog.at_level(logging.WARNING, logger="sqp_formation.runtime.agent"):
        for k, offset in enumerate(ahead):
            t = 0.2 * k
            net.advance(t)
            other.publish(key, _line_plan(1, k, t + offset, dt, rows).to_bytes())
            agent.gather(t, k)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 3, lines
    assert "sqp/t/plan/1 stamped 100 s" in lines[0] and "refused" in lines[0]
    assert "plans of robot 1 accepted again after 5 of my steps" in lines[1]
    assert "sqp/t/plan/1 stamped 101.6 s" in lines[2]
    assert agent.heard[1].stamp == pytest.approx(1.4)  # the last plan not from the future


def test_a_silent_neighbour_keeps_the_safety_margin():
    """With ``avoidance.safety_margin`` the robots keep 2 (r_safety + margin) apart; a
    neighbour kept as an obstacle (my keep-out r_safety) is r_safety + 2 margin wide."""
    scenario, net, agent, other = _agent_with_neighbour(1.0, ["avoidance.safety_margin=0.04"])
    cfg = scenario.controller
    plan = _line_plan(1, 0, 0.0, cfg.mpc.dt, np.arange(cfg.mpc.horizon + 1))
    other.publish(topic("t", "plan", 1), plan.to_bytes())
    net.advance(0.4)
    _, silent = agent.gather(0.4, 2)  # overdue: its coasting stop
    assert silent[0].radius == pytest.approx(cfg.robot.safety_radius + 0.08)
    net.advance(1.5)
    _, silent = agent.gather(1.5, 7)  # stale: inflated
    inflation = min(cfg.mpc.v_max * 1.5, agent.config.silent_inflation_cap)
    assert silent[0].radius == pytest.approx(cfg.robot.safety_radius + 0.08 + inflation)


def test_a_runtime_controller_plans_around_a_silent_neighbour():
    """swap2's QP has no obstacle slot (the scenario has no obstacle), but in the runtime a
    silent neighbour is an obstacle: the agent's controller gets slots for it
    (``with_silent_slots``) and plans around it."""
    from sims.world import with_silent_slots
    from sqp_formation.controller import SQPController
    from sqp_formation.obstacles import Obstacle

    scenario = load_scenario("swap2")
    assert scenario.controller.max_obstacles == 0
    assert with_silent_slots(scenario).controller.max_obstacles == 1
    r = scenario.controller.robot.safety_radius
    silent = Obstacle((-1.2, 0.05), r)  # on robot 0's straight path to its goal
    # without the slots (the simulator's configuration) the obstacle is not in the QP
    bare = SQPController(scenario.controller, scenario.robots[0].goal, 0)
    for controller, keeps_clear in ((make_controller(scenario, 0), True), (bare, False)):
        start = np.array(scenario.robots[0].start)
        result = controller.step(start, obstacles=[silent], k=0)
        for _ in range(5):
            result = controller.step(result.plan_states[1], obstacles=[silent])
        distance = np.hypot(*(result.plan_states[:, :2] - silent.position).T)
        assert (distance.min() >= 2 * r - 0.02) == keeps_clear, distance.min()


def test_a_restarted_agent_listens_before_it_moves():
    scenario, net, _, other = _agent_with_neighbour()
    cfg = scenario.controller
    calls = []
    controller = make_controller(scenario, 0)
    inner = controller.step

    def counted(*args, **kwargs):
        calls.append(args[3])
        return inner(*args, **kwargs)

    controller.step = counted
    ep = net.endpoint("agent/0b")
    agent = Agent(controller, ep, 0, "t", [1], AgentConfig(listen=0.5))
    start = np.array(scenario.robots[0].start)
    world = net.endpoint("world")
    world.subscribe(topic("t", "cmd", 0))
    other.subscribe(topic("t", "plan", 0))
    world.publish(topic("t", "state", 0), StateMessage(0, 0.0, start).to_bytes())
    net.advance(0.0)
    # robot 1 not heard yet: a zero command and a plan holding my position, no step
    command = agent.step_once(0.0)
    assert np.array_equal(command, np.zeros(3)) and not calls
    assert agent.stats.listening_steps == 1
    net.advance(0.01)
    held = PlanMessage.from_bytes(other.latest(topic("t", "plan", 0))[0])
    np.testing.assert_allclose(held.states, np.tile(start, (held.states.shape[0], 1)))
    # once robot 1 is heard, the controller steps
    plan = _line_plan(1, 0, 0.05, cfg.mpc.dt, np.arange(cfg.mpc.horizon + 1))
    other.publish(topic("t", "plan", 1), plan.to_bytes())
    net.advance(0.1)
    agent.step_once(0.1)
    assert len(calls) == 1 and agent.stats.listening_steps == 1
    # a neighbour never heard holds me only for ``listen`` seconds
    lonely = Agent(
        make_controller(scenario, 0), net.endpoint("agent/0c"), 0, "u", [1], AgentConfig(listen=0.5)
    )
    world.publish(topic("u", "state", 0), StateMessage(0, 0.1, start).to_bytes())
    net.advance(0.2)
    lonely.step_once(0.2)
    lonely.step_once(0.6)
    assert lonely.stats.listening_steps == 2 and lonely.stats.steps == 0
    lonely.step_once(0.8)  # 0.6 s after its first state
    assert lonely.stats.steps == 1


def test_inbox_delays_and_loses_reproducibly():
    faults = FaultConfig(loss=0.0, delay=0.1, jitter=0.0, seed=3)
    inbox = Inbox("me", faults)
    inbox.push("sqp/s/plan/1", b"a", 0.0)
    assert inbox.latest("sqp/s/plan/1", 0.05) is None
    assert inbox.latest("sqp/s/plan/1", 0.1) == (b"a", 0.1)
    # the state link is not faulted by default
    inbox.push("sqp/s/state/1", b"s", 0.0)
    assert inbox.latest("sqp/s/state/1", 0.0) == (b"s", 0.0)

    def delivered(seed):
        box = Inbox("me", FaultConfig(loss=0.3, seed=seed))
        for i in range(2000):
            box.push("sqp/s/plan/1", bytes([i % 256]), float(i))
        return box.counts()[1]["sqp/s/plan/1"]

    assert delivered(1) == delivered(1)
    assert 0.65 < delivered(1) / 2000 < 0.75


def test_random_phases_are_spread_and_seeded():
    p = random_phases(4, 8, 0.2)
    assert np.all((p >= 0) & (p < 0.2)) and np.unique(p).size == 8
    assert np.array_equal(p, random_phases(4, 8, 0.2))
    assert not np.array_equal(p, random_phases(5, 8, 0.2))


def test_async_swap4_reaches_and_is_reproducible_under_faults():
    scenario = load_scenario("swap4")
    faults = FaultConfig(loss=0.3, delay=0.1, jitter=0.05)
    a, _, agents = run_virtual(scenario, faults, seed=2)
    b, _, _ = run_virtual(scenario, faults, seed=2)
    assert a["reached"] and a["collisions"] == 0
    assert a["mean_path_length_m"] == b["mean_path_length_m"]
    assert a["messages_delivered"] == b["messages_delivered"]
    assert 0.2 < a["realised_loss"] < 0.4
    assert a["message_age_ms"]["median"] >= 100.0  # the 100 ms delay is in every age
    assert len({ag.config.phase for ag in agents.values()}) == 4


class _Raising:
    """A controller that raises on every third step (an exception inside a solver)."""

    def __init__(self, inner):
        self.inner = inner
        self.config = inner.config
        self.nu = inner.nu
        self.calls = 0

    def step(self, state, obstacles, messages, k):
        self.calls += 1
        if self.calls % 3 == 0:
            raise RuntimeError("injected solver exception")
        return self.inner.step(state, obstacles, messages, k)

    def set_formation(self, neighbours):
        self.inner.set_formation(neighbours)


def test_an_exception_in_a_step_is_a_failed_step_not_a_dead_agent():
    from sqp_formation.controller import SQPController

    def factory(cfg, goal, i):
        return _Raising(SQPController(cfg, goal, i))

    m, _, agents = run_virtual(load_scenario("swap4"), seed=1, factory=factory)
    failed = sum(a.stats.failed_steps for a in agents.values())
    assert failed == m["failed_steps"] > 0
    assert m["failed_steps"] >= m["messages_sent"] // 3 - 4
    assert m["reached"] and m["collisions"] == 0


def test_a_killed_agent_is_avoided_and_a_restarted_one_reaches():
    scenario = load_scenario("swap4")
    m, world, _ = run_virtual(scenario, seed=0, kills={1: 4.0})
    states = world.log().states
    r = scenario.controller.robot.safety_radius
    d = np.linalg.norm(states[:, :, None, :2] - states[:, None, :, :2], axis=3)
    d[:, np.arange(4), np.arange(4)] = np.inf
    assert m["watchdog_stops"] == 1
    assert m["robots_reached"] == [True, False, True, True]
    assert d.min() >= 2 * r - 0.01
    # the dead robot does not move after the watchdog stopped it (0.5 s after the kill)
    stop = round(4.6 / world.h)
    np.testing.assert_allclose(states[stop:, 1, :2] - states[stop, 1, :2], 0.0)
    m2, _, _ = run_virtual(scenario, seed=0, kills={1: 4.0}, restarts={1: 8.0})
    assert m2["reached"] and m2["collisions"] == 0 and m2["agent_runs"] == 5


class _Slow:
    """Sleeps through one step, longer than its period."""

    def __init__(self, inner, slow_call, sleep):
        self.inner, self.config, self.nu = inner, inner.config, inner.nu
        self.slow_call, self.sleep, self.calls, self.results = slow_call, sleep, 0, []

    def step(self, state, obstacles, messages, k):
        self.calls += 1
        if self.calls == self.slow_call:
            time.sleep(self.sleep)
        res = self.inner.step(state, obstacles, messages, k)
        self.results.append((k, res))
        return res


class _Recording:
    """An in-process endpoint that keeps every command it publishes."""

    def __init__(self, inner):
        self.inner = inner
        self.commands: list[CommandMessage] = []

    def publish(self, key, payload):
        if "/cmd/" in key:
            self.commands.append(CommandMessage.from_bytes(payload))
        self.inner.publish(key, payload)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_a_deadline_miss_flies_the_previous_plan_shifted():
    """The overrun is flown on the previous plan's next input, published by the deadline
    timer's thread; that thread blocks SIGINT (a Ctrl-C it took would meet OSQP's handler
    while the main thread solves)."""
    scenario = load_scenario("swap2")
    net = InProcessNetwork(clock=time.monotonic)
    ep = _Recording(net.endpoint("agent/0"))
    ctl = _Slow(make_controller(scenario, 0), slow_call=3, sleep=0.33)
    agent = Agent(ctl, ep, 0, "t", [1], AgentConfig(period=0.2))
    masks = []
    fallback = agent._deadline_fallback

    def recording_fallback(k):
        masks.append(signal.pthread_sigmask(signal.SIG_BLOCK, ()))
        fallback(k)

    agent._deadline_fallback = recording_fallback
    plant = net.endpoint("world")
    start = np.array(scenario.robots[0].start)
    plant.publish(topic("t", "state", 0), StateMessage(0, time.monotonic(), start).to_bytes())
    stats = agent.run(until=time.monotonic() + 1.5)
    assert stats.deadline_misses >= 1
    k_prev, before = ctl.results[1]
    # the commands published while step 3 overran: the step-2 plan's inputs, shifted
    overrun = [c for c in ep.commands if c.stamp > agent.tick_time(k_prev + 1) + 0.19]
    overrun = [c for c in overrun if c.stamp < agent.tick_time(k_prev + 1) + 0.33]
    assert overrun, "no command was published during the overrun"
    assert masks and all(signal.SIGINT in mask for mask in masks)
    shifted = before.plan_inputs[2]
    np.testing.assert_allclose(overrun[0].command, shifted)
    assert np.array_equal(ep.commands[-1].command, np.zeros(3))  # stop on the way out
    # the deadline timers are cancelled: none outlives the run (an uncancelled one would
    # still wait out its period here)
    assert not [t for t in threading.enumerate() if isinstance(t, threading.Timer) and t.is_alive()]


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--loss", "1.5"], "loss"),
        (["--delay", "-1"], "delay"),
        (["--jitter", "-3"], "jitter"),
        (["--max-message-age", "0"], "max-message-age"),
    ],
)
def test_run_async_bad_input_is_one_line_exit_2(extra, field):
    out = processes.run([EXE, "run", "swap2", "--async", *extra], timeout=120)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], out.stderr


def test_run_async_fail_every_makes_failed_steps_not_crashes():
    """``run --async --fail-every`` reaches the agents (it used to be dropped on the way)."""
    metrics, _, _ = run_virtual(load_scenario("swap2"), seed=0, fail_every=4)
    assert metrics["failed_steps"] > 0
    assert metrics["collisions"] == 0


def test_run_async_cli_prints_the_runtime_keys(tmp_path):
    import json

    path = tmp_path / "m.json"
    argv = [EXE, "run", "swap2", "--async", "--loss", "0.1", "--delay", "50"]
    out = processes.run([*argv, "--json", str(path)], timeout=300)
    assert out.returncode == 0, out.stderr
    m = json.loads(path.read_text())
    for key in (
        "deadline_misses",
        "message_age_ms",
        "messages_sent",
        "messages_delivered",
        "realised_loss",
        "agent_step_time_ms",
        "wall_time_s",
        "mean_path_length_m",
    ):
        assert key in m
    assert m["reached"] and m["collisions"] == 0
    assert "deadline misses" in out.stdout


def test_an_agents_solver_stops_at_half_the_period_unless_configured():
    from dataclasses import replace

    from sqp_formation.errors import ConfigError

    scenario = load_scenario("swap4")
    assert scenario.controller.solver.time_limit == 0  # simulations: no wall-clock limit
    assert make_controller(scenario, 0).config.solver.time_limit == pytest.approx(0.1)
    own = replace(scenario.controller.solver, time_limit=0.03)
    assert real_time_config(replace(scenario.controller, solver=own), 0.2).solver.time_limit == 0.03
    with pytest.raises(ConfigError, match="solver_time_fraction"):
        real_time_config(scenario.controller, 0.2, fraction=1.5)


def test_a_solve_that_would_overrun_the_budget_falls_back_in_time():
    from sqp_formation import ControllerConfig, MPCConfig, Obstacle, SolverConfig, SQPController
    from sqp_formation.status import SolveStatus

    slow = SolverConfig(eps_abs=1e-14, eps_rel=1e-14, max_iter=10**8, refine_eps_rel=0.0)
    config = ControllerConfig(mpc=MPCConfig(horizon=400), solver=slow)  # about 0.3 s unlimited
    ctl = SQPController(real_time_config(config, 0.2, fraction=0.25), (40.0, 0.0, 0.0))
    result = ctl.step(np.zeros(3), [Obstacle((2.0, 0.05), 0.5)])
    assert result.status is SolveStatus.TIME_LIMIT and result.fallback is not None
    assert np.isfinite(result.command).all()
    # how soon after the limit it returns is a wall-clock figure, measured by bench and the
    # runtime's agents (docs/runtime.md), not asserted here

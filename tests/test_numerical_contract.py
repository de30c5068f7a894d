"""The numerical contract at the library's edges: no NaN or crash from accepted values, a
failed solve or a failed step where something is unusable, a one-line error naming the field
for bad input (the audit's findings F1-F9, F11, F14-F17)."""

import math
import warnings
from dataclasses import replace

import numpy as np
import pytest

from sqp_formation import ControllerConfig, Obstacle, SQPController
from sqp_formation.bvc import BVCController
from sqp_formation.config import MIN_GIVE_WAY, AvoidanceConfig, FormationConfig, MPCConfig
from sqp_formation.errors import ConfigError, DimensionError
from sqp_formation.messages import PlanMessage, make_message
from sqp_formation.osqp_backend import OSQPBackend
from sqp_formation.reference import ReferenceController
from sqp_formation.reference import solve as reference_solve
from sqp_formation.runtime.agent import FUTURE_STAMP_PERIODS, Agent, AgentConfig
from sqp_formation.runtime.align import retime
from sqp_formation.runtime.transport import InProcessNetwork
from sqp_formation.runtime.wire import StateMessage, topic
from sqp_formation.status import SolveStatus

GOAL = (4.0, 0.0, 0.0)


def _neighbour(sender=1, k=0, position=(1.0, 0.1), heading=math.pi, horizon=20, dt=0.2):
    """A neighbour's plan holding ``position`` over the horizon, made at step ``k``."""
    states = np.tile([*position, heading], (horizon + 1, 1))
    return PlanMessage(sender, k, k * dt, np.arange(horizon + 1), states)


def _finite_result(ctl, result) -> None:
    u = np.asarray(result.command)
    assert np.all(np.isfinite(u)) and np.all(u >= ctl.u_min) and np.all(u <= ctl.u_max)
    assert np.all(np.isfinite(result.plan_states)) and np.all(np.isfinite(result.plan_inputs))
    assert np.all(np.isfinite(result.message.states))


def _config(**avoidance) -> ControllerConfig:
    base = ControllerConfig()
    return replace(base, avoidance=replace(base.avoidance, **avoidance))


# -- F1: a communication radius past sqrt(float max) ------------------------------------
@pytest.mark.parametrize("radius", [1e154, 1.5e154, 1e200, 1.7e308, 10**200])
def test_a_huge_communication_radius_reaches_everyone_without_overflow(radius):
    cfg = _config(communication_radius=radius)
    ctl = SQPController(cfg, GOAL)
    far = _neighbour(position=(1e6, 0.0))
    result = ctl.step(np.zeros(3), (), [_neighbour(), far], k=1)
    _finite_result(ctl, result)
    assert result.neighbours == 2
    bvc = BVCController(cfg, GOAL)
    normals, _ = bvc.cell(np.zeros(3), (), [_neighbour(), far])
    assert normals.shape == (2, 2)
    _finite_result(bvc, bvc.step(np.zeros(3), (), [_neighbour()], k=1))
    expected = float(radius) ** 2 if radius < 1.3e154 else math.inf  # an int's too
    assert cfg.avoidance.communication_radius_squared == expected


# -- F2, F3: the runtime agent and an unusable measured state ----------------------------
def _agent(neighbours=(1,)):
    net = InProcessNetwork()
    ctl = SQPController(ControllerConfig(), GOAL, robot_id=0)
    agent = Agent(ctl, net.endpoint("agent0"), 0, "s", list(neighbours), AgentConfig(period=0.2))
    plant, other = net.endpoint("plant"), net.endpoint("robot1")
    plant.subscribe(topic("s", "cmd", 0))
    other.subscribe(topic("s", "plan", 0))
    return net, ctl, agent, plant, other


def _publish_state(plant, t, x):
    plant.publish(topic("s", "state", 0), StateMessage(0, t, np.asarray(x, float)).to_bytes())


@pytest.mark.parametrize(
    ("bad_step", "bad"),
    [
        (0, [math.nan, 0.0, 0.0]),
        (3, [math.nan, 0.0, 0.0]),
        (3, [math.inf, 0.0, 0.0]),
        (3, [0.0, 0.0, -math.inf]),
        (3, [0.0, 0.0, 0.0, 1.0, 2.0]),
        (3, [0.0, 0.0]),
    ],
)
def test_an_unusable_measured_state_is_a_failed_step_and_the_loop_goes_on(bad_step, bad):
    net, ctl, agent, plant, other = _agent(neighbours=())
    x = np.zeros(3)
    for k in range(6):
        t = 0.2 * k
        net.advance(t)
        _publish_state(plant, t, bad if k == bad_step else x)
        command = agent.step_once(t)
        assert command is not None
        assert np.all(np.isfinite(command))
        assert np.all(command >= ctl.u_min) and np.all(command <= ctl.u_max)
        if k == bad_step:
            assert agent.stats.failed_steps == 1
            assert "measured state" in agent.stats.failures[-1]
        x = ctl.model.step(x, command)
    assert agent.stats.failed_steps == 1 and agent.stats.steps == 6
    assert np.all(np.isfinite(agent.last_state))
    # the last plan shared is finite (it is decoded, which checks it)
    sent = PlanMessage.from_bytes(other.latest(topic("s", "plan", 0))[0])
    assert np.all(np.isfinite(sent.states))


def test_a_failed_measurement_mid_run_flies_the_last_plan_shifted():
    net, ctl, agent, plant, _ = _agent(neighbours=())
    x = np.zeros(3)
    for k in range(3):
        net.advance(0.2 * k)
        _publish_state(plant, 0.2 * k, x)
        x = ctl.model.step(x, agent.step_once(0.2 * k))
    planned = agent._last_plan[2][1]  # the next input of the last plan
    net.advance(0.6)
    _publish_state(plant, 0.6, [math.nan, 0.0, 0.0])
    command = agent.step_once(0.6)
    np.testing.assert_array_equal(command, planned)
    assert agent.stats.failed_steps == 1 and agent.stats.fallbacks == 0


# -- F4, F8: neighbour plans stamped far in the future -----------------------------------
@pytest.mark.parametrize("stamp", [2e18, 1e19, 1e300])
@pytest.mark.parametrize("interpolate", [True, False])
@pytest.mark.parametrize("hold", [None, 0.5])
def test_retime_drops_a_plan_stamped_beyond_my_horizon(stamp, interpolate, hold):
    plan = _neighbour(k=3)
    plan = PlanMessage(plan.sender, plan.step, stamp, plan.indices, plan.states)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflowing cast on the way
        assert retime(plan, 1.0, 5, 0.2, 20, interpolate, hold, force=True) is None


@pytest.mark.parametrize("stamp", [1e6, 1.7e18, 1e300])
def test_the_agent_refuses_a_future_stamped_plan_and_uses_the_later_correct_ones(stamp):
    net, ctl, agent, plant, other = _agent()
    policy = ctl.config.avoidance.policy
    for k in range(5):
        t = 0.2 * k
        net.advance(t)
        _publish_state(plant, t, np.zeros(3))
        states = np.tile([1.0 + 0.1 * k, 0.5, math.pi], (21, 1))
        message = make_message(policy, 1, k, stamp if k == 0 else t, states, 20)
        other.publish(topic("s", "plan", 1), message.to_bytes())
        assert agent.step_once(t) is not None
        if k == 0:
            assert 1 not in agent.heard
    heard = agent.heard[1]
    assert heard.stamp == pytest.approx(0.8)
    np.testing.assert_allclose(heard.message.states[0, :2], [1.4, 0.5])
    assert agent.stats.failed_steps == 0
    assert FUTURE_STAMP_PERIODS * agent.config.period < stamp


# -- F5: a custom back-end's answer goes through our acceptance check ------------------
def _garbage(kind: str, n: int):
    return {
        "nan": np.full(n, np.nan),
        "inf": np.full(n, np.inf),
        "short": np.zeros(n - 3),
        "huge": np.full(n, 1e6),
        "none": None,
    }[kind]


@pytest.mark.parametrize("kind", ["nan", "inf", "short", "huge", "none"])
@pytest.mark.parametrize("origin", ["world", "robot"])
def test_a_custom_backend_that_reports_solved_with_garbage_falls_back(kind, origin):
    class Lying(OSQPBackend):
        lie = False

        def solve(self, warm_x, warm_y, hessian_changed):
            result = super().solve(warm_x, warm_y, hessian_changed)
            if not self.lie:
                return result
            return replace(result, status=SolveStatus.SOLVED, x=_garbage(kind, self.qp.n))

    base = ControllerConfig()
    cfg = replace(base, solver=replace(base.solver, origin=origin))
    ctl = SQPController(cfg, GOAL, backend=Lying)
    x = np.zeros(3)
    for k in range(6):
        ctl.backend.lie = k >= 3
        result = ctl.step(x, (), [_neighbour(k=max(k - 1, 0))], k=k)
        _finite_result(ctl, result)
        assert (result.fallback is not None) == (k >= 3), (k, result.status)
        if k >= 3:
            assert result.status is SolveStatus.NUMERICAL_ERROR
            assert np.abs(result.message.states).max() < 10.0
        x = ctl.model.step(x, result.command)


def test_a_custom_backend_with_duals_of_the_wrong_shape_falls_back():
    class ShortDuals(OSQPBackend):
        def solve(self, warm_x, warm_y, hessian_changed):
            result = super().solve(warm_x, warm_y, hessian_changed)
            return replace(result, y=result.y[:-1])

    ctl = SQPController(ControllerConfig(), GOAL, backend=ShortDuals)
    for k in range(3):
        result = ctl.step(np.zeros(3), (), [_neighbour()], k=k)
        _finite_result(ctl, result)
        assert result.status is SolveStatus.NUMERICAL_ERROR


# -- F6: the reference's NLP solver raising --------------------------------------------
@pytest.mark.parametrize("error", [RuntimeError, TypeError, IndexError, ZeroDivisionError])
def test_a_reference_nlp_solver_that_raises_is_a_failed_solve(monkeypatch, error):
    def raising(name):
        def run(*args, **kwargs):
            raise error("the NLP solver exploded")

        return run

    monkeypatch.setattr(reference_solve, "check_solver", raising)
    ctl = ReferenceController(ControllerConfig(), GOAL)
    result = ctl.step(np.zeros(3), k=0)
    _finite_result(ctl, result)
    assert result.status is SolveStatus.SOLVER_ERROR and result.fallback == "brake"


# -- F7: messages given as a one-shot iterator -----------------------------------------
def test_messages_given_as_an_iterator_are_read_once_for_the_whole_step():
    cfg = ControllerConfig()
    runs = {}
    for kind in ("list", "iterator"):
        ctl = SQPController(cfg, GOAL, robot_id=0)
        x, commands = np.zeros(3), []
        for k in range(8):
            messages = [_neighbour(position=(1.0 - 0.1 * k, 0.0), k=max(k - 1, 0))]
            given = iter(messages) if kind == "iterator" else messages
            result = ctl.step(x, iter(()) if kind == "iterator" else (), given, k=k)
            commands.append(result.command)
            x = ctl.model.step(x, result.command)
        runs[kind] = np.array(commands)
    np.testing.assert_array_equal(runs["iterator"], runs["list"])


def test_the_bvc_reads_iterators_once_too():
    obstacles = [Obstacle((0.3, 0.0), 0.2)]  # I am inside its keep-out: a violation
    messages = [_neighbour(position=(1.0, 0.0))]
    a = BVCController(ControllerConfig(), GOAL).step(np.zeros(3), obstacles, messages, k=1)
    b = BVCController(ControllerConfig(), GOAL).step(
        np.zeros(3), iter(obstacles), iter(messages), k=1
    )
    np.testing.assert_array_equal(a.command, b.command)
    assert any(a.violations.values())
    assert a.violations == b.violations and a.neighbours == b.neighbours


# -- F16: the step index -------------------------------------------------------------
@pytest.mark.parametrize("k", [math.nan, -1, 2**32, 1.5, "3", True])
def test_the_step_index_is_checked_before_anything_changes(k):
    for cls in (SQPController, BVCController):
        ctl = cls(ControllerConfig(), GOAL)
        with pytest.raises(ConfigError, match=r"^k: "):
            ctl.step(np.zeros(3), k=k)
        assert ctl.plan is None and ctl._sent is None
    last = SQPController(ControllerConfig(), GOAL).step(np.zeros(3), k=np.int64(2**32 - 1))
    assert last.message.step == 2**32 - 1


# -- F11, F9: configuration bounds -----------------------------------------------------
def test_map_bounds_of_three_axes_are_refused():
    with pytest.raises(ConfigError, match=r"^map_bounds: expected \(\(x_min"):
        MPCConfig(map_bounds=((0, 1), (0, 1), (0, 1)))
    with pytest.raises(ConfigError, match=r"^map_bounds: "):
        MPCConfig(map_bounds=((0, 1),))
    assert MPCConfig(map_bounds=[[0, 1], [-2, 2]]).map_bounds == ((0.0, 1.0), (-2.0, 2.0))


@pytest.mark.parametrize("give_way", [1e-300, 1e-5, MIN_GIVE_WAY / 2])
def test_give_way_has_a_lower_bound(give_way):
    with pytest.raises(ConfigError, match=r"^give_way: must be >= 0\.01"):
        AvoidanceConfig(give_way=give_way)
    ctl = SQPController(_config(give_way=MIN_GIVE_WAY), GOAL)
    for k in range(3):
        result = ctl.step(np.zeros(3), (), [_neighbour(k=max(k - 1, 0))], k=k)
        assert result.fallback is None, result.status


# -- F14, F15, F17: errors that name the field -------------------------------------------
def test_bad_containers_and_values_are_one_line_errors_naming_the_field():
    ctl = SQPController(ControllerConfig(), GOAL)
    formed = SQPController(ControllerConfig(formation=FormationConfig(max_neighbours=2)), GOAL)
    cases = [
        (lambda: ctl.step(["a", "b", "c"]), DimensionError, r"^state: expected 3 finite"),
        (lambda: ctl.set_goal("abc"), DimensionError, r"^goal: expected 3 finite"),
        (lambda: ctl.step(np.zeros(3), messages=None), ConfigError, r"^messages: expected"),
        (lambda: ctl.step(np.zeros(3), obstacles=None), ConfigError, r"^obstacles: expected"),
        (
            lambda: ctl.step(np.zeros(3), obstacles=Obstacle((1.0, 0.0), 0.2)),
            ConfigError,
            r"^obstacles: expected",
        ),
        (
            lambda: ctl.step(np.zeros(3), messages=[_neighbour(), {"sender": 2}]),
            ConfigError,
            r"^messages\[1\]: expected a PlanMessage, got dict",
        ),
        (lambda: formed.set_formation({1: "1.0"}), ConfigError, r"^formation\[1\]: expected"),
        (lambda: formed.set_formation({1: True}), ConfigError, r"^formation\[1\]: expected"),
    ]
    for call, error, pattern in cases:
        with pytest.raises(error, match=pattern) as caught:
            call()
        assert "\n" not in str(caught.value)
    assert ctl.plan is None and formed.formation == {}
    formed.set_formation({1: np.float32(1.5), 2: 2})
    assert formed.formation == {1: 1.5, 2: 2.0}


def test_a_robot_in_map_coordinates_far_from_the_origin_is_solved_centred():
    """UTM-like coordinates (450 km east, 5400 km north) with the default world origin:
    every solution is past max_abs_value (1e5), so each step is solved again centred on
    the robot (before, every step fell back and the robot never moved)."""
    offset = np.array([4.5e5, 5.4e6, 0.0])
    ctl = SQPController(ControllerConfig(), offset + GOAL)
    x, dt = offset.copy(), ctl.config.mpc.dt
    for k in range(40):
        result = ctl.step(x, (), (), k=k)
        assert result.fallback is None, (k, result.status)
        _finite_result(ctl, result)
        v, phi, omega = result.command
        x = x + dt * np.array([v * np.cos(x[2] + phi), v * np.sin(x[2] + phi), omega])
    assert np.linalg.norm(x[:2] - offset[:2] - GOAL[:2]) < 0.05
    assert ctl.centred_retries == 40

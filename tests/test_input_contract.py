"""The input contract at the library's edges, second round: upper limits of weights and
lengths where OSQP's infinity makes the QP meaningless, no silent coercion of bools,
complex numbers or strings, numpy arrays wherever a list of numbers is taken, OSQP never
printing on data we send it, and every back-end's infeasibility verdict reported."""

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import osqp
import pytest

from sqp_formation import ControllerConfig, Obstacle, SQPController
from sqp_formation import config as config_module
from sqp_formation.config import (
    AvoidanceConfig,
    FormationConfig,
    MPCConfig,
    Relaxation,
    RobotGeometry,
    SQPConfig,
)
from sqp_formation.errors import ConfigError, DimensionError
from sqp_formation.messages import PlanMessage
from sqp_formation.mpc_qp import INF
from sqp_formation.osqp_backend import OSQPBackend
from sqp_formation.status import SolveStatus

GOAL = (2.0, 0.0, 0.0)

# a constructor per bounded field, and the field its error names
BOUNDED = {
    "state_weight[0]": lambda v: MPCConfig(state_weight=(v, 1.0, 0.1)),
    "terminal_weight[2]": lambda v: MPCConfig(terminal_weight=(1.0, 1.0, v)),
    "input_weight[1]": lambda v: MPCConfig(input_weight=(0.5, v, 0.05)),
    "effort_weight[0]": lambda v: MPCConfig(effort_weight=np.array([v, 20.0, 0.05])),
    "l1_weight": lambda v: Relaxation(l1_weight=v),
    "l2_weight": lambda v: Relaxation(l2_weight=v),
    "rest_damping": lambda v: SQPConfig(rest_damping=v),
    "weight": lambda v: FormationConfig(weight=v),
    "heading_weight": lambda v: FormationConfig(heading_weight=v),
    "damping": lambda v: FormationConfig(damping=v),
    "radius": lambda v: RobotGeometry(radius=v),
    "safety_distance": lambda v: RobotGeometry(safety_distance=v),
    "safety_margin": lambda v: AvoidanceConfig(safety_margin=v),
    "obstacle radius": lambda v: Obstacle((0.0, 0.0), v),
}


def _neighbour(position, horizon=20):
    return PlanMessage(1, 0, 0.0, np.arange(horizon + 1), np.tile([*position, 0.0], (21, 1)))


def _finite(ctl, result) -> None:
    u = result.command
    assert np.all(np.isfinite(u)) and np.all(u >= ctl.u_min) and np.all(u <= ctl.u_max)
    assert np.all(np.isfinite(result.plan_states))


# -- huge finite settings ----------------------------------------------------------------
@pytest.mark.parametrize("field", BOUNDED)
@pytest.mark.parametrize("value", [1e300, 1e30, 10**40])
def test_a_weight_or_length_past_the_limit_is_refused_naming_the_field(field, value):
    name = "radius" if field == "obstacle radius" else field
    with pytest.raises(ConfigError, match=rf"^{re_escape(name)}: must be <= 1e\+29") as caught:
        BOUNDED[field](value)
    assert "\n" not in str(caught.value)
    BOUNDED[field](1e29)  # the limit itself is accepted


def re_escape(text: str) -> str:
    return text.replace("[", r"\[").replace("]", r"\]")


def test_at_the_length_limit_every_keep_out_is_a_finite_bound_below_osqps_infinity():
    """Every length at MAX_LENGTH, a neighbour and an obstacle inside the keep-outs: the
    rows' bounds stay finite and below the infinity OSQP uses (the QP's own), so no
    keep-out is read as no constraint, and the step's command is finite and in bounds."""
    infinity = float(osqp.OSQP().constant("OSQP_INFTY"))
    assert config_module.OSQP_INFINITY == infinity == INF
    big = config_module.MAX_LENGTH
    base = ControllerConfig()
    cfg = replace(
        base,
        robot=RobotGeometry(radius=big, safety_distance=big),
        avoidance=replace(base.avoidance, safety_margin=big),
    )
    ctl = SQPController(cfg, GOAL)
    result = ctl.step(np.zeros(3), [Obstacle((0.5, 0.0), big)], [_neighbour((0.3, 0.0))], k=0)
    _finite(ctl, result)
    qp = ctl.qp
    bounded = (qp.l > -infinity) | (qp.u < infinity)
    assert np.all(np.isfinite(qp.l) | (qp.l == -np.inf)) and np.all(qp.l <= qp.u)
    assert np.abs(qp.l[qp.l > -infinity]).max() >= 2 * big  # the keep-outs are in
    assert np.all(np.abs(qp.l[bounded & (qp.l > -infinity)]) < infinity)
    assert np.all(np.abs(qp.u[bounded & (qp.u < infinity)]) < infinity)


# -- OSQP prints nothing -------------------------------------------------------------------
def test_a_bound_past_osqps_infinity_never_reaches_osqp(capfd):
    """A robot 9.5e29 m out, inside an obstacle of radius 1e29 there: in world coordinates
    the obstacle row's lower bound is past 1e30. OSQP refused such an update, printing
    "ERROR in osqp_update_data_vec", and solved the QP before it again."""
    state = np.array([9.5e29, 0.0, 0.0])
    for backend in ("osqp", "osqp+piqp"):
        base = ControllerConfig()
        cfg = replace(base, solver=replace(base.solver, backend=backend))
        ctl = SQPController(cfg, state + GOAL)
        for k in range(3):
            result = ctl.step(state, [Obstacle((9.5e29, 0.0), 1e29)], (), k=k)
            _finite(ctl, result)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


@pytest.mark.parametrize("bad", ["l > u", "nan"])
def test_the_osqp_backend_does_not_send_bounds_osqp_refuses(capfd, bad):
    ctl = SQPController(ControllerConfig(), GOAL)
    ctl.step(np.zeros(3), (), (), k=0)
    qp, backend = ctl.qp, OSQPBackend(ctl.qp, ctl.config.solver)
    row = int(np.flatnonzero(qp.u < INF)[0])
    qp.l[row] = qp.u[row] + 1.0 if bad == "l > u" else math.nan
    result = backend.solve(np.zeros(qp.n), None, True)
    assert result.status is SolveStatus.NUMERICAL_ERROR
    assert result.iterations == 0  # not solved at all (a NaN bound ran to max_iter)
    assert capfd.readouterr() == ("", "")


# -- no silent coercion ----------------------------------------------------------------
@pytest.mark.parametrize(
    "value",
    [
        np.array([1 + 2j, 0, 0]),
        [True, 0, 0],
        [True, 0.0, 0.0],
        np.array([True, False, False]),
        [np.bool_(True), 0.0, 0.0],
        ["1", "0", "0"],
        ["1", 0, 0],
        [b"1", 0, 0],
        [None, 0.0, 0.0],
        [10**400, 0, 0],
        np.array([1.0, 0.0, 0.0], dtype=object),
        np.zeros((3, 3)),
    ],
)
def test_a_state_or_goal_that_is_not_real_numbers_is_refused(value):
    ctl = SQPController(ControllerConfig(), GOAL)
    for name, call in (("state", lambda: ctl.step(value, k=0)), ("goal", ctl.set_goal)):
        with pytest.raises(DimensionError, match=rf"^{name}: expected 3 finite real") as caught:
            call(value) if name == "goal" else call()
        assert "\n" not in str(caught.value)
    assert ctl.plan is None and ctl.goal.tolist() == list(GOAL)
    for real in ([0, 0, 0], (0.0, 0, 0.0), np.zeros(3, np.float32), np.zeros(3, np.int64)):
        assert ctl._check_state(real).dtype == np.float64
    assert ctl._check_state([np.float32(0.5), np.int64(1), 2]).tolist() == [0.5, 1.0, 2.0]


def test_message_arrays_with_a_bool_among_numbers_are_refused():
    states = [[0.0, 0.0, 0.0], [True, 0.0, 0.0], [0.0, 0.0, 0.0]]
    with pytest.raises(DimensionError, match=r"^states: expected real numbers"):
        PlanMessage(1, 0, 0.0, [0, 1, 2], states)
    with pytest.raises(DimensionError, match=r"^indices: expected integers"):
        PlanMessage(1, 0, 0.0, [0, True, 2], np.zeros((3, 3)))
    with pytest.raises(DimensionError, match=r"^states: expected real numbers"):
        PlanMessage(1, 0, 0.0, [0, 1, 2], np.zeros((3, 3)) + 0j)
    message = PlanMessage(1, 0, 0.0, np.arange(3, dtype=np.int32), [[0, 0, 0]] * 3)
    assert message.states.dtype == np.float64 and message.indices.dtype == np.int64


# -- numpy arrays where a list of numbers is taken -------------------------------------
def test_numpy_arrays_and_scalars_are_taken_where_a_list_of_numbers_is():
    listed = Obstacle((1.0, 0.5), 0.25, (0.125, 0.0))  # exact in float32 too
    for given in (
        Obstacle(np.array([1.0, 0.5]), np.float64(0.25), np.array([0.125, 0.0])),
        Obstacle(np.array([1.0, 0.5], np.float32), np.float32(0.25), np.array([0.125, 0])),
        Obstacle((np.int64(1), np.float32(0.5)), 0.25, (np.float16(0.125), np.uint8(0))),
    ):
        assert given == listed
        assert all(type(v) is float for v in (*given.position, given.radius, *given.velocity))
    assert Obstacle((0, 0), np.int64(1)).radius == 1.0
    a = SQPController(ControllerConfig(), GOAL).step(np.zeros(3), [listed], (), k=0)
    b = SQPController(ControllerConfig(), GOAL).step(
        np.zeros(3), [Obstacle(np.array([1, 0.5]), np.float32(0.25), np.array([0.125, 0]))], (), k=0
    )
    assert a.command.tobytes() == b.command.tobytes()
    mpc = MPCConfig(
        state_weight=np.array([10.0, 10.0, 0.1]),
        input_weight=np.array([0.5, 0.001, 0.05], np.float32),
        map_bounds=np.array([[-1, 3], [-2, 2]]),
    )
    assert mpc.state_weight == (10.0, 10.0, 0.1) and mpc.map_bounds == ((-1.0, 3.0), (-2.0, 2.0))
    assert all(type(v) is float for v in mpc.input_weight)
    for bad, pattern in (
        (lambda: Obstacle(np.array([True, False]), 0.2), r"^position\[0\]: expected a number"),
        (lambda: Obstacle(np.zeros((1, 2)), 0.2), r"^position: expected a list of 2"),
        (lambda: Obstacle((0.0, 0.0), np.bool_(True)), r"^radius: expected a number"),
        (lambda: MPCConfig(map_bounds=np.zeros((3, 2))), r"^map_bounds: expected \(\("),
    ):
        with pytest.raises(ConfigError, match=pattern) as caught:
            bad()
        assert "\n" not in str(caught.value)


# -- every back-end's infeasibility verdict --------------------------------------------
@pytest.mark.parametrize("backend", ["clarabel", "scs"])
def test_a_qpsolvers_solver_reports_an_infeasible_qp_as_infeasible(backend):
    pytest.importorskip("qpsolvers")
    pytest.importorskip(backend)
    base = ControllerConfig()
    obstacle = replace(base.relaxation.obstacle, mode="hard")
    cfg = replace(
        base,
        relaxation=replace(base.relaxation, obstacle=obstacle),
        solver=replace(base.solver, backend=backend),
    )
    ctl = SQPController(cfg, GOAL)
    with pytest.warns(UserWarning):  # qpsolvers' own note of the solver's status
        result = ctl.step(np.zeros(3), [Obstacle((0.1, 0.0), 0.5)], (), k=0)
    assert result.status is SolveStatus.PRIMAL_INFEASIBLE
    assert result.infeasible_qps == 1 and result.fallback == "brake"


def test_the_qpsolvers_statuses_map_to_ours():
    from sqp_formation.qpsolvers_backend import solution_status

    def solution(found, **extras):
        return SimpleNamespace(found=found, extras=extras)

    clarabel = [
        ("Solved", SolveStatus.SOLVED),
        ("AlmostSolved", SolveStatus.SOLVED_INACCURATE),
        ("PrimalInfeasible", SolveStatus.PRIMAL_INFEASIBLE),
        ("AlmostDualInfeasible", SolveStatus.DUAL_INFEASIBLE),
        ("MaxIterations", SolveStatus.MAX_ITER),
        ("MaxTime", SolveStatus.TIME_LIMIT),
        ("InsufficientProgress", SolveStatus.NUMERICAL_ERROR),
        ("Unsolved", SolveStatus.UNSOLVED),
        ("SomethingNew", SolveStatus.UNSOLVED),
    ]
    for name, ours in clarabel:
        assert solution_status("clarabel", solution(name == "Solved", status=name)) is ours
    assert solution_status("scs", solution(False, status_val=-2)) is SolveStatus.PRIMAL_INFEASIBLE
    assert solution_status("scs", solution(False, status_val=-1)) is SolveStatus.DUAL_INFEASIBLE
    assert solution_status("highs", solution(True)) is SolveStatus.SOLVED
    assert solution_status("highs", solution(False)) is SolveStatus.UNSOLVED
    assert solution_status("clarabel", None) is SolveStatus.UNSOLVED


@pytest.mark.parametrize("robot", ["1", 1.9, 1.0, True, -1, 2**16, None])
def test_a_formation_neighbour_that_is_no_robot_id_is_refused(robot):
    """Formation neighbours are robot ids (a message's sender, a u16): "1" and 1.9 were
    taken as robot 1."""
    config = ControllerConfig(formation=FormationConfig(max_neighbours=2))
    ctl = SQPController(config, goal=(1.0, 0.0, 0.0), robot_id=0)
    with pytest.raises(ConfigError, match=r"^formation\[") as caught:
        ctl.set_formation({robot: 1.0})
    assert "\n" not in str(caught.value)
    assert ctl.formation == {}
    ctl.set_formation({np.int64(1): 1.0, 65535: 2.0})
    assert ctl.formation == {1: 1.0, 65535: 2.0}
    assert all(type(j) is int for j in ctl.formation)


@pytest.mark.parametrize("robot", ["1", 1.9, True, -1, 2**16])
def test_a_controllers_own_id_that_is_no_robot_id_is_refused(robot):
    """Its own id is a message's sender too: "1", 1.9 and True were taken as robot 1,
    and 65536 failed only at the first step's message."""
    with pytest.raises(ConfigError, match=r"^robot_id: ") as caught:
        SQPController(ControllerConfig(), GOAL, robot_id=robot)
    assert "\n" not in str(caught.value)
    assert SQPController(ControllerConfig(), GOAL, robot_id=np.int64(3)).robot_id == 3

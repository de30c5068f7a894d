"""The nonlinear reference controller: derivatives, agreement with the convex controller at
its fixed point, closed loop past an obstacle, and the fallback."""

import functools
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sims.metrics import run_metrics
from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation import (
    ControllerConfig,
    MPCConfig,
    Obstacle,
    Relaxation,
    RelaxationConfig,
    SolverConfig,
    SolveStatus,
    SQPConfig,
    SQPController,
)
from sqp_formation.config import AvoidanceConfig, FormationConfig
from sqp_formation.errors import ConfigError
from sqp_formation.messages import align_many, make_message
from sqp_formation.model import make_model
from sqp_formation.reference import (
    FormationTargets,
    ReferenceController,
    RobotCircles,
    StepProblem,
    constraint_violation,
    formation_targets,
    nonlinear_cost,
)
from sqp_formation.reference.nlp import NLP
from sqp_formation.reference.rows import build_rows
from sqp_formation.reference.transcriptions import MultipleShooting, SingleShooting
from sqp_formation.subproblem import HalfPlaneTerms
from sqp_formation.truth import cost_terms, make_cost
from sqp_formation.truth import merit as truth_merit

CONVERGED = ControllerConfig(
    sqp=SQPConfig(mode="converged", max_iterations=50, tolerance=1e-6),
    solver=SolverConfig(eps_abs=1e-7, eps_rel=1e-7, max_iter=100_000),
    # the optimisers alone: the safety layer stands the first step still (nobody heard yet)
    # and re-rolls the plan from there, which is not what these tests compare
    avoidance=AvoidanceConfig(safety_layer=False),
)
H = 1e-6  # central-difference step


def central_difference(f, z: np.ndarray) -> np.ndarray:
    """(len(f(z)), z.size) Jacobian (or (z.size,) gradient) by central differences."""
    cols = []
    for i in range(z.size):
        e = np.zeros(z.size)
        e[i] = H
        cols.append((np.asarray(f(z + e)) - np.asarray(f(z - e))) / (2 * H))
    return np.stack(cols, axis=-1)


# -- derivatives --------------------------------------------------------------------------
def random_nlp(model: str, seed: int, single: bool = False) -> tuple[NLP, np.ndarray]:
    """An NLP with every kind of row (obstacles, robot half-planes or circles, map soft or
    hard, formation band) and the formation cost, and a random point z."""
    rng = np.random.default_rng(seed)
    N = 8
    polar = model == "polar"
    soft = Relaxation("soft", l1_weight=30.0, l2_weight=20.0)
    map_rel = soft if seed < 2 else Relaxation("hard")
    cfg = ControllerConfig(
        mpc=MPCConfig(model=model, horizon=N, map_bounds=((-0.5, 1.5), (-0.6, 0.9))),
        relaxation=RelaxationConfig(obstacle=soft, map=map_rel, robot=Relaxation("hard")),
        formation=FormationConfig(band=0.3, max_neighbours=2),
        avoidance=AvoidanceConfig(mode="one_sided" if seed % 2 else "buffered"),
    )
    nx = 3 if polar else 2
    nu = nx
    state = np.zeros(nx)
    state[:2] = rng.uniform(-0.2, 0.2, 2)
    if polar:
        state[2] = rng.uniform(-1, 1)
    goal = np.r_[1.0, 0.5, 0.3][:nx]
    last = rng.uniform(-0.5, 0.5, nu)
    if polar:
        last[0] = rng.choice([0.02, 0.5])  # below / above the speed floor
    centres = rng.uniform(-0.5, 0.8, (2, N, 2))
    radii = np.array([0.2, 0.3])
    if seed % 2:
        robots = RobotCircles(rng.uniform(-0.5, 0.8, (2, N, 2)), rng.random((2, N)) > 0.3, 0.8)
    else:
        normal = rng.normal(size=(2, N, 2))
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        robots = HalfPlaneTerms(normal, rng.uniform(-0.5, 0.5, (2, N)), rng.random((2, N)) > 0.3)
    their = np.zeros((2, N, nx))
    their[..., :2] = rng.uniform(-0.5, 1.0, (2, N, 2))
    if polar:
        their[..., 2] = rng.uniform(-1, 1, (2, N))
    formation = FormationTargets(np.array([0.7, 1.1]), their, rng.random((2, N)) > 0.2)
    problem = StepProblem(centres, radii, robots, formation, None)
    cost = make_cost(cfg, goal, last, formation)
    rows = build_rows(cfg, problem, state, nu, hard_map_rows=single)
    nlp = (SingleShooting if single else MultipleShooting)(cfg, make_model(cfg), state, cost, rows)
    X = np.vstack([state, state + rng.uniform(-0.6, 0.6, (N, nx))])
    U = rng.uniform(-0.8, 0.8, (N, nu))
    if polar:
        U[:, 0] = rng.uniform(0.05, 0.8, N)
        U[:, 1] = rng.uniform(-1, 1, N)  # |Delta phi| < pi: away from wrap's jumps
        X[1:, 2] = rng.uniform(-1, 1, N)
    z = nlp.pack(X, U)
    z[nlp.nX + nlp.nU :] = rng.uniform(0.0, 0.5, rows.slacks)
    return nlp, z


@pytest.mark.parametrize("single", [False, True], ids=["multiple", "single"])
@pytest.mark.parametrize("model", ["polar", "single_integrator"])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_gradient_and_jacobians_match_central_differences(model, seed, single):
    nlp, z = random_nlp(model, seed, single)
    rows = nlp.rows
    assert rows.c_stage.size and rows.slacks  # circles (obstacles, band) with slacks
    assert rows.l_stage.size or (seed == 3 and not single)  # half-planes or map rows
    g = nlp.gradient(z)
    np.testing.assert_allclose(g, central_difference(nlp.objective, z), rtol=1e-6, atol=1e-5)
    if not single:
        np.testing.assert_allclose(
            nlp.dynamics_jacobian(z), central_difference(nlp.dynamics, z), rtol=1e-6, atol=1e-8
        )
        assert np.isfinite(nlp.lower[: nlp.nX]).any() == (seed >= 2)  # hard map: bounds
    np.testing.assert_allclose(
        nlp.inequality_jacobian(z),
        central_difference(nlp.inequalities, z),
        rtol=1e-6,
        atol=1e-8,
    )


def _flown_plan(cfg, seed: int):
    """A polar plan rolled out from random inputs within the bounds (speeds at or above
    the speed floor), so that every row the NLP drops is out of reach; and the problem of
    every soft class (obstacles, priced robot half-planes, map, formation band) around it."""
    rng = np.random.default_rng(seed)
    N = cfg.mpc.horizon
    state = np.array([0.0, 0.0, rng.uniform(-1, 1)])
    U = np.column_stack(
        [
            rng.uniform(cfg.mpc.speed_floor, cfg.mpc.v_max, N),
            rng.uniform(-1, 1, N),
            rng.uniform(-0.5, 0.5, N),
        ]
    )
    X = np.vstack([state, np.zeros((N, 3))])
    for n in range(N):
        X[n + 1] = make_model(cfg).step(X[n], U[n])
    P = X[1:, :2]
    centres = P[None] + rng.normal(scale=0.2, size=(2, N, 2))  # near the path
    normal = rng.normal(size=(2, N, 2))
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    offset = np.einsum("snk,nk->sn", normal, P) + rng.uniform(-0.1, 0.1, (2, N))
    robots = HalfPlaneTerms(normal, offset, rng.random((2, N)) > 0.3, rng.uniform(0.2, 1.0, (2, N)))
    their = np.zeros((1, N, 3))
    their[0, :, :2] = P + rng.normal(scale=0.5, size=(N, 2))
    formation = FormationTargets(np.array([0.4]), their, rng.random((1, N)) > 0.2)
    radii = np.array([0.1, 0.2])
    return state, X, U, centres, radii, robots, formation


def _soft_config(map_bounds):
    soft = Relaxation("soft", l1_weight=30.0, l2_weight=20.0)
    return ControllerConfig(
        mpc=MPCConfig(horizon=12, map_bounds=map_bounds),
        relaxation=RelaxationConfig(obstacle=soft, map=soft, robot=soft, formation=soft),
        formation=FormationConfig(band=0.05, max_neighbours=1),
    )


@pytest.mark.parametrize("seed", range(4))
def test_rows_violations_and_slack_prices_are_the_truths(seed):
    """One truth: on a plan within reach, the NLP's rows fall short by exactly
    ``truth.violations`` per class, and its objective at the least feasible slacks is
    ``truth.merit`` (cost + each row's violation priced by ``truth.slack_weight``)."""
    cfg = _soft_config(((-0.3, 0.6), (-0.4, 0.5)))
    state, X, U, centres, radii, robots, formation = _flown_plan(cfg, seed)
    goal, last = np.array([2.0, 1.0, 0.5]), np.array([0.3, 0.1, 0.0])
    model, N = make_model(cfg), cfg.mpc.horizon
    cost = make_cost(cfg, goal, last, formation)
    no_obstacle = (np.zeros((0, N, 2)), np.zeros(0))
    truth = constraint_violation(cfg, X, centres, radii, robots, formation)
    assert min(truth.values()) > 0  # every class is violated somewhere
    for name, (c, r, rob, form, map_bounds) in {
        "obstacle": (centres, radii, None, None, None),
        "robot": (*no_obstacle, robots, None, None),
        "formation": (*no_obstacle, None, formation, None),
        "map": (*no_obstacle, None, None, cfg.mpc.map_bounds),
    }.items():
        one = replace(cfg, mpc=replace(cfg.mpc, map_bounds=map_bounds))
        if name != "formation":
            one = replace(one, formation=replace(one.formation, band=None))
        rows = build_rows(one, StepProblem(c, r, rob, form, None), state, 3)
        nlp = SingleShooting(one, model, state, cost, rows)
        z = nlp.pack(X, U)
        z[nlp.nU :] = 0.0
        shortfall = max(0.0, -float(nlp.inequalities(z).min()))
        assert shortfall == pytest.approx(truth[name], rel=1e-12, abs=1e-15), name
    problem = StepProblem(centres, radii, robots, formation, None)
    for nlp_class in (MultipleShooting, SingleShooting):
        rows = build_rows(cfg, problem, state, 3, hard_map_rows=nlp_class is SingleShooting)
        nlp = nlp_class(cfg, model, state, cost, rows)
        merit = truth_merit(cfg, goal, X, U, last, centres, radii, robots, formation)
        assert nlp.objective(nlp.pack(X, U)) == pytest.approx(merit, rel=1e-12)


def test_blas_threads_are_limited_during_a_solve_and_restored_after():
    from threadpoolctl import threadpool_info

    from sqp_formation.reference.solve import blas_threads

    def counts():
        return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

    before = counts()
    assert before  # numpy's and scipy's OpenBLAS
    with blas_threads(1):
        assert counts() == [1] * len(before)
    assert counts() == before
    with blas_threads(None):
        assert counts() == before


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"solver": "cvxpy"}, "solver"),
        ({"maxiter": 0}, "maxiter"),
        ({"maxiter": 2.5}, "maxiter"),
        ({"ftol": -1.0}, "ftol"),
        ({"ftol": float("nan")}, "ftol"),
        ({"blas_threads": 0}, "blas_threads"),
        ({"transcription": "collocation"}, "transcription"),
    ],
)
def test_bad_solver_settings_name_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        ReferenceController(ControllerConfig(), (1.0, 0.0, 0.0), **kwargs)


@pytest.mark.parametrize("model", ["polar", "single_integrator"])
def test_single_shooting_rollout_and_state_jacobian(model):
    nlp, z = random_nlp(model, 5, single=True)
    X, U, _ = nlp.unpack(z)
    model_ = nlp.model
    np.testing.assert_allclose(X[1:], model_.step(X[:-1], U), atol=1e-12)  # eq. 4.5 exactly

    def states(u):
        return nlp.rollout(u.reshape(U.shape))[0].ravel()

    J = nlp.state_jacobian(U).reshape(X.size, U.size)
    np.testing.assert_allclose(J, central_difference(states, U.ravel()), rtol=1e-6, atol=1e-8)


def test_cost_gradient_includes_q0_and_matches_nonlinear_cost():
    nlp, z = random_nlp("polar", 4)
    X, U, s = nlp.unpack(z)
    value, dX, dU = cost_terms(nlp.cost, X, U)
    f = nlp.objective(z) - float(nlp.rows.l1 @ s + nlp.rows.l2 @ (s * s))
    assert value == pytest.approx(f, rel=1e-12)

    # the state gradient by rows, the measured state included
    def of_x(x):
        return cost_terms(nlp.cost, x.reshape(X.shape), U, gradient=False)[0]

    np.testing.assert_allclose(dX.ravel(), central_difference(of_x, X.ravel()), atol=1e-5)

    def of_u(u):
        return cost_terms(nlp.cost, X, u.reshape(U.shape), gradient=False)[0]

    np.testing.assert_allclose(dU.ravel(), central_difference(of_u, U.ravel()), atol=1e-5)


def test_delta_phi_0_is_dropped_below_the_speed_floor():
    cfg = ControllerConfig()
    N = cfg.mpc.horizon
    X = np.zeros((N + 1, 3))
    U = np.tile([0.5, 0.4, 0.0], (N, 1))

    def cost(last):
        return nonlinear_cost(cfg, (1.0, 0.0, 0.0), X, U, last)

    slow = cfg.mpc.speed_floor / 2
    assert cost([slow, 0.0, 0.0]) == pytest.approx(cost([slow, 2.0, 0.0]), abs=1e-12)
    fast = [0.5, 0.0, 0.0], [0.5, 2.0, 0.0]
    dphi = cfg.mpc.effort_weight[1] * (2.0 - 0.4) ** 2 - cfg.mpc.effort_weight[1] * 0.4**2
    assert cost(fast[1]) - cost(fast[0]) == pytest.approx(dphi, rel=1e-9)


def _crawl_plan(cfg, speed: float, phi_slow: float):
    """A plan at 0.5 m/s, phi 0.2, whose stage 5 moves at ``speed`` with ``phi_slow``."""
    N = cfg.mpc.horizon
    U = np.tile([0.5, 0.2, 0.0], (N, 1))
    U[5] = [speed, phi_slow, 0.0]
    return np.zeros((N + 1, 3)), U


def test_low_speed_phi_is_the_plans_above_the_floor_and_held_below_half_of_it():
    cfg = ControllerConfig()
    floor, last, goal = cfg.mpc.speed_floor, np.array([0.5, 0.2, 0.0]), (1.0, 0.0, 0.0)

    def cost(speed, phi_slow, rest_speed=floor):
        X, U = _crawl_plan(cfg, speed, phi_slow)
        return nonlinear_cost(cfg, goal, X, U, last, rest_speed=rest_speed)

    # at and above the floor the plan is scored as given
    assert cost(floor, 2.5) == pytest.approx(cost(floor, 2.5, rest_speed=0.0), rel=1e-12)
    # at half the floor and below, phi is the previous stage's: any direction costs the same
    for speed in (0.0, 0.25 * floor, 0.5 * floor):
        assert cost(speed, 2.5) == pytest.approx(cost(speed, 0.2), rel=1e-12)
    # in between the direction counts, partly
    mid = 0.75 * floor
    assert cost(mid, 0.2) < cost(mid, 2.5) < cost(mid, 2.5, rest_speed=0.0)


@settings(max_examples=60, deadline=None)
@given(
    # the ends of the blend (half the floor, the floor: 0.04, 0.08 m/s) and anywhere
    speed=st.one_of(st.sampled_from([0.04, 0.08]), st.floats(1e-5, 0.2)),
    phi_slow=st.floats(-3.0, 3.0),
)
def test_true_cost_is_continuous_in_a_stages_speed(speed, phi_slow):
    # a hard hold at one speed made the merit jump there and stalled the converged SQP
    cfg = ControllerConfig()
    last, goal = np.array([0.5, 0.2, 0.0]), (1.0, 0.0, 0.0)

    def cost(v):
        X, U = _crawl_plan(cfg, v, phi_slow)
        return nonlinear_cost(cfg, goal, X, U, last, rest_speed=cfg.mpc.speed_floor)

    # the scored cost changes by at most (largest slope) x (speed change): the blend's
    # slope is 1.5 / (floor / 2) times the phi terms' jump (R_eff (pi)^2 twice, at most)
    h = 1e-6
    bound = 1.5 / (0.5 * cfg.mpc.speed_floor) * 4 * cfg.mpc.effort_weight[1] * np.pi**2 * 2 * h
    assert abs(cost(speed + h) - cost(speed - h)) <= bound + 1e-6


def test_heading_errors_are_wrapped():
    cfg = ControllerConfig()
    N = cfg.mpc.horizon
    X = np.zeros((N + 1, 3))
    U = np.zeros((N, 3))
    near = nonlinear_cost(cfg, (0.0, 0.0, 0.1), X, U, np.zeros(3))
    X[:, 2] = 2 * np.pi  # the same heading, one turn on
    assert nonlinear_cost(cfg, (0.0, 0.0, 0.1), X, U, np.zeros(3)) == pytest.approx(near)


# -- agreement with the convex controller at its fixed point -------------------------------
@pytest.mark.parametrize("goal", [(2.0, 0.0, 0.0), (0.0, 2.0, 0.0)])
def test_first_plan_agrees_with_converged_convex_controller(goal):
    cfg = CONVERGED
    convex = SQPController(cfg, goal).step(np.zeros(3))
    ref = ReferenceController(cfg, goal).step(np.zeros(3))
    assert convex.status.usable and ref.status == SolveStatus.SOLVED
    assert ref.fallback is None
    floor = cfg.mpc.speed_floor
    # below the speed floor the convex controller's phi is its kept direction, not the
    # direction of the QP's (tiny) velocity: evaluate its plan with phi held (blended) there
    j_convex = nonlinear_cost(
        cfg, goal, convex.plan_states, convex.plan_inputs, np.zeros(3), rest_speed=floor
    )
    j_ref = nonlinear_cost(cfg, goal, ref.plan_states, ref.plan_inputs, np.zeros(3))
    assert j_ref == pytest.approx(j_convex, rel=5e-3)
    assert j_ref <= j_convex * (1 + 1e-6)  # the reference is optimal for the true cost
    gap = np.abs(ref.plan_states[:, :2] - convex.plan_states[:, :2])
    assert gap.max() < 0.03
    np.testing.assert_allclose(ref.command[0], convex.command[0], atol=1e-3)


def test_single_integrator_agrees_with_converged_convex_controller():
    cfg = ControllerConfig(
        mpc=MPCConfig(model="single_integrator"), sqp=CONVERGED.sqp, solver=CONVERGED.solver
    )
    obstacles = [Obstacle((2.0, 0.05), 0.5)]
    goal = (4.0, 0.0)
    convex = SQPController(cfg, goal).step(np.zeros(2), obstacles)
    ref = ReferenceController(cfg, goal).step(np.zeros(2), obstacles)
    assert ref.status == SolveStatus.SOLVED
    j_convex = nonlinear_cost(cfg, goal, convex.plan_states, convex.plan_inputs, np.zeros(2))
    j_ref = nonlinear_cost(cfg, goal, ref.plan_states, ref.plan_inputs, np.zeros(2))
    assert j_ref == pytest.approx(j_convex, rel=5e-3)
    assert np.abs(ref.plan_states - convex.plan_states).max() < 0.03


def _unlayered(cfg: ControllerConfig) -> ControllerConfig:
    """``cfg`` without the safety layer: the NLP's own plan (the layer's first-step hold
    would re-roll it from rest, into the obstacle)."""
    return replace(cfg, avoidance=replace(cfg.avoidance, safety_layer=False))


def test_single_and_multiple_shooting_find_the_same_plan():
    scenario = load_scenario("obstacle")
    cfg, goal = _unlayered(scenario.controller), scenario.robots[0].goal
    plans = []
    for transcription in ("multiple_shooting", "single_shooting"):
        ctl = ReferenceController(cfg, goal, transcription=transcription)
        r = ctl.step(np.zeros(3), scenario.obstacles)
        assert r.status == SolveStatus.SOLVED and max(r.violations.values()) < 1e-6
        plans.append(r)
    a, b = plans
    assert np.abs(a.plan_states[:, :2] - b.plan_states[:, :2]).max() < 0.01
    cost = [nonlinear_cost(cfg, goal, r.plan_states, r.plan_inputs, np.zeros(3)) for r in plans]
    assert cost[0] == pytest.approx(cost[1], rel=1e-4)


# -- the step's result ------------------------------------------------------------------------
def test_step_result_has_the_controllers_interface():
    cfg = _unlayered(ControllerConfig())
    ctl = ReferenceController(cfg, (2.0, 1.0, 0.5), robot_id=3, backend=object())
    N = ctl.horizon
    assert ctl.plan is None
    r = ctl.step(np.zeros(3), [Obstacle((1.0, 0.5), 0.2)])
    assert r.status.usable and r.fallback is None
    assert r.plan_states.shape == (N + 1, 3) and r.plan_inputs.shape == (N, 3)
    assert np.all((ctl.u_min <= r.plan_inputs) & (r.plan_inputs <= ctl.u_max))
    np.testing.assert_array_equal(r.command, r.plan_inputs[0])
    assert r.sqp_iterations == 1 and r.qp_iterations > 0
    assert r.solver_time == r.solve_time and 0 < r.solver_time <= r.step_time
    assert set(r.violations) == {"obstacle", "map", "robot"}
    assert max(r.violations.values()) < 1e-6
    assert r.message == make_message(cfg.avoidance.policy, 3, 0, 0.0, r.plan_states, N)
    states, inputs = ctl.plan
    np.testing.assert_array_equal(states, r.plan_states)
    # the plan obeys eq. 4.5
    np.testing.assert_allclose(
        ctl.model.step(states[:-1], inputs), states[1:], atol=10 * cfg.solver.residual_tolerance
    )
    r2 = ctl.step(states[1])
    assert r2.message.step == 1


def test_ipopt_needs_cyipopt():
    try:
        import cyipopt  # noqa: F401
    except ImportError:
        with pytest.raises(ConfigError, match="cyipopt"):
            ReferenceController(ControllerConfig(), (1.0, 0.0, 0.0), solver="ipopt")
    else:  # pragma: no cover - cyipopt is optional
        r = ReferenceController(ControllerConfig(), (1.0, 0.0, 0.0), solver="ipopt").step(
            np.zeros(3)
        )
        assert r.status.usable


def test_formation_targets_are_the_aligned_messages_of_the_neighbours_that_sent():
    cfg = ControllerConfig(formation=FormationConfig(max_neighbours=2))
    N = cfg.mpc.horizon
    plan = np.zeros((N + 1, 3))
    plan[:, 0] = np.linspace(1.0, 2.0, N + 1)
    plan[:, 2] = np.linspace(3.0, 3.3, N + 1)
    messages = [make_message(cfg.avoidance.policy, 1, 4, 0.8, plan, N)]
    ours = formation_targets(cfg, {1: 1.5, 2: 1.0}, messages, 5)
    states, valid = align_many(messages, 5, N, cfg.avoidance.interpolate)
    np.testing.assert_array_equal(ours.desired, [1.5])  # robot 2 sent nothing
    np.testing.assert_array_equal(ours.states, states[:, 1:])  # at k+1..k+N
    np.testing.assert_array_equal(ours.valid, valid[:, 1:])
    assert ours.valid[0, 0] and not ours.valid[0, -1]  # the plan ends at step 4 + N
    ref = ReferenceController(cfg, (0.0, 0.0, 0.0))
    ref.set_formation({1: 1.5, 2: 1.0})
    theirs = ref.problem(np.zeros(3), (), messages, 5).formation
    for a, b in zip(ours, theirs, strict=True):
        np.testing.assert_array_equal(a, b)


def test_buffered_robot_constraints_are_the_convex_controllers_halfplanes():
    cfg = ControllerConfig()
    N = cfg.mpc.horizon
    other = np.tile([1.0, 0.3, np.pi], (N + 1, 1))
    messages = [make_message(cfg.avoidance.policy, 1, 0, 0.0, other, N)]
    convex = SQPController(cfg, (2.0, 0.0, 0.0))
    # from rest, with the neighbour parked beside the way, SLSQP needs 300-600 iterations
    # here: at the default 300 it stopped at the limit on an AMD EPYC and converged on an
    # Intel Xeon (the same wheels; BLAS kernels round differently)
    ref = ReferenceController(cfg, (2.0, 0.0, 0.0), maxiter=600)
    sub = convex.subproblem(np.zeros(3), (), messages, k=1)
    problem = ref.problem(np.zeros(3), (), messages, k=1)
    hp = sub.halfplanes["robot"]
    assert isinstance(problem.robots, HalfPlaneTerms) and problem.robots.active.any()
    for name in ("normal", "offset", "active"):
        np.testing.assert_array_equal(getattr(problem.robots, name), getattr(hp, name))
    r = ref.step(np.zeros(3), (), messages, k=1)
    assert r.status.usable and r.neighbours == 1 and r.violations["robot"] < 1e-6


def test_one_sided_keeps_the_true_circle():
    cfg = ControllerConfig(avoidance=AvoidanceConfig(mode="one_sided"))
    N = cfg.mpc.horizon
    other = np.tile([1.0, 0.05, np.pi], (N + 1, 1))  # parked on my way to the goal
    messages = [make_message(cfg.avoidance.policy, 1, 0, 0.0, other, N)]
    ref = ReferenceController(cfg, (2.0, 0.0, 0.0))
    r = ref.step(np.zeros(3), (), messages, k=1)
    assert r.status.usable
    gap = np.linalg.norm(r.plan_states[1:, :2] - other[0, :2], axis=1)
    assert gap.min() >= 2 * cfg.robot.safety_radius - 1e-6
    circles = ref.problem(r.plan_states[1], (), messages, k=2).robots
    assert isinstance(circles, RobotCircles)
    assert constraint_violation(cfg, r.plan_states, robots=circles)["robot"] < 1e-6


# -- closed loop -----------------------------------------------------------------------------
def test_closed_loop_passes_the_obstacle_and_reaches_the_goal():
    scenario = load_scenario("obstacle")
    log = simulate(scenario, controller_factory=ReferenceController)
    m = run_metrics(log, scenario.controller.mpc.input_weight)
    assert m["reached"]
    assert m["min_obstacle_clearance_m"] >= 0.31
    assert m["collisions"] == 0
    assert np.all(np.isfinite(log.commands))


# -- failure and fallback --------------------------------------------------------------------
HARD = RelaxationConfig(obstacle=Relaxation("hard"), map=Relaxation("hard"))


def check_command(ctl, r):
    assert np.all(np.isfinite(r.command))
    assert np.all((ctl.u_min <= r.command) & (r.command <= ctl.u_max))
    assert np.all(np.isfinite(r.plan_states)) and np.all(np.isfinite(r.plan_inputs))


def test_infeasible_hard_problem_brakes_without_a_plan():
    cfg = ControllerConfig(relaxation=HARD)
    ctl = ReferenceController(cfg, (4.0, 0.0, 0.0))
    r = ctl.step(np.zeros(3), [Obstacle((0.3, 0.0), 0.5)])  # the robot is inside its keep-out
    assert not r.status.usable
    assert r.fallback == "brake" and not r.recovered
    check_command(ctl, r)
    np.testing.assert_array_equal(r.command[[0, 2]], 0.0)


def test_infeasible_hard_problem_falls_back_to_the_shifted_plan():
    # the fallback itself: the safety layer would keep its first step out of the obstacle
    cfg = ControllerConfig(relaxation=HARD, avoidance=AvoidanceConfig(safety_layer=False))
    ctl = ReferenceController(cfg, (4.0, 0.0, 0.0))
    q = np.zeros(3)
    for _ in range(3):
        r = ctl.step(q)
        q = ctl.model.step(q, r.command)
    previous = ctl.plan[1].copy()
    r = ctl.step(q, [Obstacle((q[0] + 0.2, q[1]), 0.5)])
    assert not r.status.usable
    assert r.fallback == "shifted_plan" and r.sqp_iterations == 2
    check_command(ctl, r)
    np.testing.assert_allclose(r.command[0], previous[1, 0], atol=1e-9)  # u_1 of the old plan
    assert np.all(r.plan_inputs[-1] == [0.0, r.plan_inputs[-1, 1], 0.0])  # braking tail


def test_residual_check_rejects_an_inaccurate_solution():
    cfg = ControllerConfig(solver=SolverConfig(residual_tolerance=1e-300))
    ctl = ReferenceController(cfg, (2.0, 0.0, 0.0))
    r = ctl.step(np.zeros(3))
    assert r.status in (SolveStatus.RESIDUAL_CHECK_FAILED, SolveStatus.NUMERICAL_ERROR)
    assert r.fallback == "brake"
    check_command(ctl, r)


def _plain(scenario):
    """The scenario driven by the plain real-time iteration (no refinement, crawl cone,
    rest damping or give-way price): the runs whose sampled states these two tests were
    written for. With
    the defaults' driver, the obstacle run's step-2 sample (accelerating from rest) ends
    the converged mode's trust region at +0.107 % (README, "Known defects")."""
    c = scenario.controller
    c = replace(
        c,
        solver=replace(c.solver, refine_eps_rel=0.0),
        sqp=replace(c.sqp, crawl_cone=False, rest_damping=0.0),
        avoidance=replace(c.avoidance, give_way=1.0),
    )
    return replace(scenario, controller=c)


def test_converged_convex_matches_the_reference_while_speeds_saturate():
    """Along the obstacle run (speeds at v_max, the obstacle's constraint active) the convex
    controller iterated to convergence reaches the reference's true cost to 0.1 %. Scoring
    unclipped iterates (above v_max between the speed polygon's tangent points) left it
    0.1-0.6 % above."""
    from sims.compare import open_loop

    rows = open_loop(_plain(load_scenario("obstacle")), every=4, samples=5)
    assert len(rows) == 5
    for row in rows:
        assert row["reference"]["status"] == "solved"
        assert row["converged"]["cost_gap"] < 1e-3, row
        assert row["converged"]["violation_m"] < 1e-3, row


def test_converged_convex_matches_the_reference_when_robots_arrive_at_a_crawl():
    """Pentagon robots arriving at their slots (step 42 of the undamped run, plans ending
    at a crawl): the QP alone reverses a slow tail, which in the thesis's inputs turns phi
    by pi; with the linearised v >= 0 row and the shifted plan as the merit to beat, the
    converged controller is within 1 % of the reference (it was up to +221 % above)."""
    from sims.compare import open_loop

    scenario = _plain(load_scenario("pentagon"))
    c = scenario.controller
    c = replace(
        c,
        solver=replace(c.solver, eps_rel=1e-4),
        formation=replace(c.formation, damping=0.0),
    )
    rows = open_loop(replace(scenario, controller=c), every=40, samples=2)
    assert [r["step"] for r in rows] == [2] * 5 + [42] * 5
    for row in rows:
        assert row["reference"]["status"] == "solved"
        assert row["converged"]["cost_gap"] < 1e-2, row
        # robot 2 at step 2 keeps a soft robot constraint 1.2 cm short at the optimum (the
        # reference too): the convexification adds no violation of its own
        assert row["converged"]["violation_m"] <= row["reference"]["violation_m"] + 1e-3, row


@pytest.mark.parametrize("name", ["swap4", "pentagon"])
def test_the_real_time_iteration_is_within_5_percent_of_the_reference(name):
    """``compare swap4`` / ``compare pentagon``'s open loop with the defaults: on every
    sample the reference solved, the true cost of the real-time iteration's plan is within
    5 % of the reference's and the converged plan's within 1 %, and the converged plan
    violates the true constraints by 1 cm at most (the real-time iteration's plans: the
    next test). Before the refinement, the crawl cone, the rest
    damping, damping 100 and the give-way price were the defaults, swap4 was at +19.5 %
    (10.3 mm) and the pentagon at +52.9 % (README, "The nonlinear reference")."""
    rows = _open_loop(name)
    assert len(rows) >= 24
    for row in rows:
        if row["reference"]["status"] != "solved":
            continue
        assert row["rti"]["cost_gap"] < 0.05, row
        assert row["converged"]["cost_gap"] < 0.01, row
        assert row["converged"]["violation_m"] <= 0.01, row


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(
            "swap4",
            marks=pytest.mark.xfail(
                strict=True,
                reason="known defect: with the safety layer driving, the real-time iteration's "
                "plan at swap4's step 18 (robot 1) pays 13.1 mm of robot-row slack where the "
                "reference pays 1.4 mm (docs/safety.md); 10 mm or less before the layer",
            ),
        ),
        "pentagon",
    ],
)
def test_the_real_time_iterations_plans_violate_the_true_constraints_by_1_cm_at_most(name):
    """``compare``'s open loop: no real-time-iteration plan violates the true constraints
    (the reference's set) by more than 1 cm on a sample the reference solved."""
    for row in _open_loop(name):
        if row["reference"]["status"] == "solved":
            assert row["rti"]["violation_m"] <= 0.01, row


@functools.cache
def _open_loop(name: str):
    from sims.compare import open_loop

    return open_loop(load_scenario(name))

from dataclasses import replace

import numpy as np
import osqp
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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
from sqp_formation.config import AvoidanceConfig
from sqp_formation.errors import ConfigError
from sqp_formation.osqp_backend import OSQPBackend, check_solution, map_status

HARD = RelaxationConfig(obstacle=Relaxation("hard"), map=Relaxation("hard"))


def run_to_goal(goal, start=(0.0, 0.0, 0.0), cfg=None, steps=150, obstacles=()):
    cfg = cfg or ControllerConfig()
    ctl = SQPController(cfg, goal)
    q = np.array(start, dtype=float)
    results = []
    for _ in range(steps):
        r = ctl.step(q, obstacles)
        results.append(r)
        q = ctl.model.step(q, r.command)
        if np.hypot(*(q[:2] - np.asarray(goal)[:2])) < 0.05:
            break
    return q, results


@pytest.mark.parametrize("goal", [(0.0, 2.0, 0.0), (-2.0, 0.0, 0.0), (0.0, -2.0, np.pi)])
def test_start_at_rest_with_goal_beside_or_behind_reaches_it(goal):
    q, results = run_to_goal(goal)
    assert np.hypot(*(q[:2] - np.asarray(goal[:2]))) < 0.1
    assert len(results) < 100  # no stall: well under 20 s
    assert not any(r.used_fallback for r in results)


def test_goal_behind_moves_on_the_first_step():
    # the QP's first plan (the safety layer would hold this first step: nobody heard yet)
    cfg = ControllerConfig(avoidance=AvoidanceConfig(safety_layer=False))
    ctl = SQPController(cfg, (-2.0, 0.0, 0.0))
    r = ctl.step(np.zeros(3))
    velocity = ctl.model.velocity(np.zeros(3), r.command)
    assert velocity[0] < -0.05  # moving towards the goal behind, not stalled


def test_warm_start_cuts_osqp_iterations_on_the_following_step():
    cfg = ControllerConfig(solver=SolverConfig(eps_abs=1e-5, eps_rel=1e-5))
    obstacles = [Obstacle((2.0, 0.05), 0.5)]
    ctl = SQPController(cfg, (4.0, 0.0, 0.0))
    q = np.zeros(3)
    warm, cold = [], []
    for k in range(25):
        if k >= 3:
            # the same QP, solved by a fresh OSQP without warm start
            sub = ctl.subproblem(q, obstacles)
            ctl.qp.write(sub)
            x0 = np.zeros(ctl.qp.n)
            cold.append(OSQPBackend(ctl.qp, cfg.solver).solve(x0, None, False).iterations)
        r = ctl.step(q, obstacles)
        if k >= 3:
            warm.append(r.qp_iterations)
        q = ctl.model.step(q, r.command)
    assert np.median(warm) < np.median(cold)
    assert sum(warm) < 0.8 * sum(cold)


def test_refine_continues_only_the_qps_that_stop_at_the_first_termination_check():
    # the same warm-started QPs along a run, solved at eps_rel 1e-3 without and with
    # refine_eps_rel, against a 1e-9 solve: the early stops (25 iterations) are the
    # inaccurate ones and the refinement brings them closer; the others are untouched
    loose = SolverConfig(refine_eps_rel=0.0)
    refined = SolverConfig(refine_eps_rel=1e-4)
    tight = SolverConfig(eps_abs=1e-9, eps_rel=1e-9, max_iter=100000, refine_eps_rel=0.0)
    obstacles = [Obstacle((2.0, 0.05), 0.5)]
    ctl = SQPController(ControllerConfig(solver=loose), (4.0, 0.0, 0.0))
    q = np.zeros(3)
    early, late = [], []
    for k in range(30):
        if k >= 3:
            ctl.qp.write(ctl.subproblem(q, obstacles))
            warm = ctl.warm_start(*ctl.start_point(q))
            a, b, best = (
                OSQPBackend(ctl.qp, s).solve(warm[0].copy(), warm[1], True)
                for s in (loose, refined, tight)
            )
            assert best.status is SolveStatus.SOLVED
            error_a = np.abs(a.x - best.x).max()
            error_b = np.abs(b.x - best.x).max()
            if a.iterations <= 25:
                early.append((error_a, error_b, b.iterations))
            else:
                late.append((a.x, b.x, a.iterations, b.iterations))
        r = ctl.step(q, obstacles)
        q = ctl.model.step(q, r.command)
    assert len(early) >= 5 and late
    errors_a, errors_b, iterations = np.array(early).T
    assert np.all(iterations > 25)  # it went on
    assert np.median(errors_b) < 0.5 * np.median(errors_a)
    for xa, xb, ia, ib in late:
        assert ia == ib and np.array_equal(xa, xb)


def test_the_continuation_checks_termination_every_refine_check_termination_iterations():
    # the same QPs along a run, each solved by a new back-end, continued with a check every
    # 5 and every 25 iterations: ADMM's iterates are the same, so the 5-check stops at the
    # first multiple of 5 past 25 that meets refine_eps_rel, never after the 25-check; a
    # QP that is not continued (more than 25 iterations at eps_rel) is checked every 25, as
    # without refinement, and a back-end kept over the run checks the next QP at 25 again
    loose = SolverConfig(refine_eps_rel=0.0)
    often = SolverConfig(refine_eps_rel=1e-4, refine_check_termination=5)
    rarely = SolverConfig(refine_eps_rel=1e-4, refine_check_termination=25)
    obstacles = [Obstacle((2.0, 0.05), 0.5)]
    ctl = SQPController(ControllerConfig(solver=loose), (4.0, 0.0, 0.0))
    kept = OSQPBackend(ctl.qp, often)  # one back-end for the whole run
    q = np.zeros(3)
    early, late, kept_iterations = [], [], []
    for k in range(30):
        if k >= 3:
            ctl.qp.write(ctl.subproblem(q, obstacles))
            warm = ctl.warm_start(*ctl.start_point(q))
            kept_iterations.append(kept.solve(warm[0].copy(), warm[1], True).iterations)
            inside = kept._solver._solver.get_settings()  # the compiled solver's own copy
            assert (inside.check_termination, inside.eps_rel) == (25, often.eps_rel)
            a, b, c = (
                OSQPBackend(ctl.qp, s).solve(warm[0].copy(), warm[1], True)
                for s in (loose, often, rarely)
            )
            assert a.status is b.status is c.status is SolveStatus.SOLVED
            (early if a.iterations <= 25 else late).append((b.iterations, c.iterations))
            if a.iterations > 25:
                assert a.iterations == b.iterations == c.iterations
                np.testing.assert_array_equal(a.x, b.x)
        r = ctl.step(q, obstacles)
        q = ctl.model.step(q, r.command)
    assert len(early) >= 5 and late
    often_iterations, rarely_iterations = np.array(early).T
    assert np.all(often_iterations > 25) and np.all(often_iterations % 5 == 0)
    assert np.all(often_iterations <= rarely_iterations)
    assert np.any(often_iterations % 25 != 0)  # stopped between two 25-checks
    assert any(i % 25 for i in kept_iterations)  # the kept back-end continued too


def test_the_continuation_checks_as_often_as_the_first_phase_unless_told():
    # refine_check_termination None (the default) follows check_termination, as the
    # continuation did before the setting existed: the same runs as 50 given explicitly
    def run(**solver):
        config = ControllerConfig(solver=SolverConfig(check_termination=50, **solver))
        ctl = SQPController(config, (4.0, 0.0, 0.0))
        q, out = np.zeros(3), []
        for _ in range(20):
            r = ctl.step(q, [Obstacle((2.0, 0.05), 0.5)])
            out.append((r.qp_iterations, *r.command))
            q = ctl.model.step(q, r.command)
        return out

    assert SolverConfig().refine_check_termination is None
    default = run()
    assert default == run(refine_check_termination=50)
    assert default != run(refine_check_termination=25)  # some QPs are continued


def test_refine_check_termination_must_be_a_positive_integer():
    with pytest.raises(ConfigError, match="refine_check_termination"):
        SolverConfig(refine_check_termination=0)


def test_refine_eps_rel_must_not_be_negative():
    with pytest.raises(ConfigError, match="refine_eps_rel"):
        SolverConfig(refine_eps_rel=-1e-4)


def test_osqp_check_interval_and_rho_default_to_osqps_own_and_reach_it():
    # the defaults are OSQP's, so passing them changes nothing; other values reach OSQP,
    # and the continuation then follows a "solved" at the first (5-iteration) check
    import osqp
    import scipy.sparse as sp

    bare = osqp.OSQP()
    bare.setup(
        P=sp.eye(1, format="csc"),
        q=np.ones(1),
        A=sp.eye(1, format="csc"),
        l=-np.ones(1),
        u=np.ones(1),
        verbose=False,
    )
    assert SolverConfig().check_termination == bare.settings.check_termination
    assert SolverConfig().rho == bare.settings.rho
    fast = SolverConfig(check_termination=5, rho=0.5)
    ctl = SQPController(ControllerConfig(solver=fast), (4.0, 0.0, 0.0))
    assert ctl.backend._solver.settings.check_termination == 5
    assert ctl.backend._solver.settings.rho == 0.5
    assert ctl.backend._first_check == 5
    r = ctl.step(np.zeros(3), [Obstacle((2.0, 0.05), 0.5)])
    assert r.qp_iterations % 5 == 0
    for field, value in (("check_termination", 0), ("rho", 0.0), ("check_termination", 2.5)):
        with pytest.raises(ConfigError, match=field):
            SolverConfig(**{field: value})


@settings(max_examples=40, deadline=None)
@given(
    x=st.floats(-3, 3),
    y=st.floats(-3, 3),
    th=st.floats(-np.pi, np.pi),
    gx=st.floats(-3, 3),
    gy=st.floats(-3, 3),
    ox=st.floats(-3, 3),
    oy=st.floats(-3, 3),
    hard=st.booleans(),
)
def test_commands_are_finite_and_within_bounds(x, y, th, gx, gy, ox, oy, hard):
    cfg = ControllerConfig(relaxation=HARD if hard else RelaxationConfig())
    ctl = SQPController(cfg, (gx, gy, 0.0))
    q = np.array([x, y, th])
    obstacles = [Obstacle((ox, oy), 0.4)]
    for _ in range(4):
        r = ctl.step(q, obstacles)
        assert np.all(np.isfinite(r.command)) and np.all(np.isfinite(r.plan_states))
        assert np.all(r.command >= ctl.u_min - 1e-12) and np.all(r.command <= ctl.u_max + 1e-12)
        q = ctl.model.step(q, r.command)


def test_infeasible_hard_problem_falls_back_to_braking_without_a_plan():
    cfg = ControllerConfig(relaxation=HARD)
    ctl = SQPController(cfg, (4.0, 0.0, 0.0))
    # the robot is deep inside the keep-out circle: no input gets it out in one step
    r = ctl.step(np.array([1.9, 0.0, 0.0]), [Obstacle((2.0, 0.0), 0.5)])
    assert not r.status.usable
    assert r.fallback == "brake"
    assert r.command[0] == 0.0 and np.all(np.isfinite(r.command))


def test_infeasible_hard_problem_uses_the_previous_plan_then_brakes():
    # the fallback itself: the safety layer would keep its first step out of the obstacle
    cfg = ControllerConfig(
        relaxation=HARD, mpc=MPCConfig(horizon=5), avoidance=AvoidanceConfig(safety_layer=False)
    )
    ctl = SQPController(cfg, (4.0, 0.0, 0.0))
    q = np.zeros(3)
    for _ in range(4):
        good = ctl.step(q)
        q = ctl.model.step(q, good.command)
    blocked = [Obstacle((q[0] + 0.05, q[1]), 0.5)]
    r = ctl.step(q, blocked)
    assert r.fallback == "shifted_plan" and not r.status.usable
    # atol: a plan's steering angle of -4e-16 is flown as 0 (seen with osqp+piqp)
    np.testing.assert_allclose(r.command, good.plan_inputs[1], atol=1e-12)
    fallbacks = [ctl.step(q, blocked).fallback for _ in range(5)]
    assert fallbacks[-1] == "brake"
    assert ctl.step(q, blocked).command[0] == 0.0


def test_warm_start_is_reset_after_a_failed_solve():
    cfg = ControllerConfig(relaxation=HARD)
    ctl = SQPController(cfg, (4.0, 0.0, 0.0))
    ctl.step(np.zeros(3))
    assert ctl._warm is not None
    ctl.step(np.array([1.9, 0.0, 0.0]), [Obstacle((2.0, 0.0), 0.5)])
    assert ctl._warm is None
    r = ctl.step(np.zeros(3))  # recovers from a cold start
    assert r.status.usable and r.fallback is None


def test_every_osqp_status_is_mapped_and_only_solved_is_usable():
    for status in osqp.SolverStatus:
        mapped = map_status(status.value)
        assert isinstance(mapped, SolveStatus)
        assert mapped.usable == (
            status in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
        )
    assert map_status(12345) is SolveStatus.UNSOLVED


def test_finite_garbage_and_residual_failures_are_rejected():
    ctl = SQPController(ControllerConfig(), (4.0, 0.0, 0.0))
    qp, s = ctl.qp, ControllerConfig().solver
    ctl.qp.write(ctl.subproblem(np.zeros(3)))
    garbage = np.full(qp.n, 2e9)
    assert check_solution(qp, s, garbage, np.zeros(qp.m), SolveStatus.SOLVED, 10, 0, 0).status is (
        SolveStatus.NUMERICAL_ERROR
    )
    wrong = np.zeros(qp.n)
    wrong[qp.states[0]] = [1.0, 0.0, 0.0]  # violates q_0 = measured state by 1 m
    assert check_solution(qp, s, wrong, np.zeros(qp.m), SolveStatus.SOLVED, 10, 0, 0).status is (
        SolveStatus.RESIDUAL_CHECK_FAILED
    )
    nan = np.full(qp.n, np.nan)
    assert check_solution(qp, s, nan, None, SolveStatus.SOLVED, 1, 0, 0).status is (
        SolveStatus.NUMERICAL_ERROR
    )


def test_converged_mode_iterates_and_reaches_a_fixed_point():
    cfg = ControllerConfig(
        sqp=SQPConfig(mode="converged", max_iterations=30, tolerance=1e-4),
        solver=SolverConfig(eps_abs=1e-6, eps_rel=1e-6),
    )
    ctl = SQPController(cfg, (4.0, 0.0, 0.0))
    obstacles = [Obstacle((2.0, 0.05), 0.5)]
    q = np.zeros(3)
    for _ in range(6):
        r = ctl.step(q, obstacles)
        q = ctl.model.step(q, r.command)
    assert r.sqp_iterations > 1
    # at the fixed point the plan satisfies the true (nonlinear) dynamics
    defect = ctl.model.step(r.plan_states[:-1], r.plan_inputs) - r.plan_states[1:]
    assert np.max(np.abs(defect)) < 5e-3


@pytest.mark.parametrize("name", ["single", "obstacle", "dynamic_obstacle"])
def test_builtin_scenarios_reach_with_clearance_and_no_fallback(name):
    from sims.metrics import run_metrics

    scenario = load_scenario(name)
    log = simulate(scenario)
    m = run_metrics(log, scenario.controller.mpc.input_weight)
    assert m["reached"]
    assert m["fallbacks"] == 0
    if m["min_obstacle_clearance_m"] is not None:
        assert m["min_obstacle_clearance_m"] >= 0.31


def test_robot_centred_qp_has_the_world_qps_minimiser():
    tight = dict(eps_abs=1e-9, eps_rel=1e-9, max_iter=200_000, polish=True)
    plans = {}
    for origin in ("world", "robot"):
        cfg = ControllerConfig(solver=SolverConfig(origin=origin, **tight))
        ctl = SQPController(cfg, (4.0, 1.0, 0.0))
        q = np.array([0.3, -0.2, 0.4])
        obstacles = [Obstacle((2.0, 0.5), 0.5)]
        for _ in range(3):
            r = ctl.step(q, obstacles)
            q = ctl.model.step(q, r.command)
        plans[origin] = r.plan_states
    np.testing.assert_allclose(plans["robot"], plans["world"], atol=1e-5)


def _moved(scenario, dx: float, dy: float, origin: str = "robot"):
    """The scenario with every position (robots, obstacles, map) moved by (dx, dy) m, its
    QPs in ``origin`` coordinates."""
    from dataclasses import replace

    robots = tuple(
        replace(
            r,
            start=(r.start[0] + dx, r.start[1] + dy, r.start[2]),
            goal=(r.goal[0] + dx, r.goal[1] + dy, r.goal[2]),
        )
        for r in scenario.robots
    )
    obstacles = tuple(
        replace(o, position=(o.position[0] + dx, o.position[1] + dy)) for o in scenario.obstacles
    )
    c = scenario.controller
    mpc = c.mpc
    if mpc.map_bounds is not None:
        (x0, x1), (y0, y1) = mpc.map_bounds
        mpc = replace(mpc, map_bounds=((x0 + dx, x1 + dx), (y0 + dy, y1 + dy)))
    solver = replace(c.solver, origin=origin)
    return replace(
        scenario, robots=robots, obstacles=obstacles, controller=replace(c, mpc=mpc, solver=solver)
    )


def test_robot_centred_closed_loop_does_not_depend_on_the_world_origin():
    # in world coordinates this run falls back at every step 1000 m out (OSQP's relative
    # tolerance grows with the data; its solutions then fail the 1 cm residual check)
    from sims.metrics import run_metrics

    base = load_scenario("obstacle")
    runs = [
        run_metrics(simulate(_moved(base, dx, dy)), base.controller.mpc.input_weight)
        for dx, dy in ((0.0, 0.0), (1000.0, -500.0))
    ]
    for m in runs:
        assert m["reached"] and m["fallbacks"] == 0
    assert abs(runs[0]["mean_path_length_m"] - runs[1]["mean_path_length_m"]) < 1e-3
    assert runs[0]["travel_time_s"] == runs[1]["travel_time_s"]


def test_world_qps_far_out_that_fail_the_check_are_solved_centred_on_the_robot():
    # swap4 60 m out in world coordinates: OSQP's relative tolerance lets solutions through
    # that fail the 1 cm residual check (without the second solve: 406 fallbacks, and the
    # swap never completes); with its QP data under 9 m (at the origin) nothing is solved twice
    from sims.metrics import run_metrics

    base = load_scenario("swap4")
    for dx, far in ((0.0, False), (60.0, True)):
        controllers: list[SQPController] = []

        def factory(config, goal, robot_id, made=controllers):
            made.append(SQPController(config, goal, robot_id))
            return made[-1]

        log = simulate(_moved(base, dx, dx, origin="world"), controller_factory=factory)
        m = run_metrics(log, base.controller.mpc.input_weight)
        assert m["reached"] and m["fallbacks"] == 0
        retries = sum(c.centred_retries for c in controllers)
        assert (retries > 0) == far, retries


def test_unknown_origin_names_the_field():
    with pytest.raises(ConfigError, match="origin"):
        SolverConfig(origin="moon")


def _crawl_angles(cone: bool, goal, steps: int = 120):
    """cos(angle between the plan's velocity and the held direction e) at the stages that
    crawl behind a faster one (speeds > 1 cm/s), over a run from rest to ``goal``."""
    cfg = ControllerConfig(sqp=SQPConfig(crawl_cone=cone))
    ctl = SQPController(cfg, goal)
    q, cosines = np.zeros(3), []
    for _ in range(steps):
        sub = ctl.subproblem(q)
        _, wbar = ctl.start_point(q)
        fast = np.hypot(wbar[:, 0], wbar[:, 1]) > cfg.mpc.speed_floor
        crawl = ~fast & np.logical_or.accumulate(fast)
        r = ctl.step(q)
        # the inscribed polygon's facets 0 and 3 sit at +-22.5 degrees from e
        e = sub.speed_normals[:, 0] - sub.speed_normals[:, 3]
        e /= np.linalg.norm(e, axis=1)[:, None]
        w = ctl._inputs[:, :2]
        speed = np.linalg.norm(w, axis=1)
        keep = crawl & (speed > 0.01)
        cosines.extend(np.einsum("ij,ij->i", e[keep], w[keep]) / speed[keep])
        q = ctl.model.step(q, r.command)
    return np.array(cosines), q


@pytest.mark.parametrize("goal", [(2.0, 1.0, 1.5), (-1.0, 0.5, 0.0)])
def test_crawl_cone_keeps_a_slowing_plan_from_reversing_its_tail(goal):
    free, _ = _crawl_angles(False, goal)
    coned, q = _crawl_angles(True, goal)
    assert free.size and coned.size
    assert free.min() < -0.5  # without it the crawling tail turns back (> 120 degrees)
    # within 67.5 degrees of e, up to OSQP's tolerance (1e-3 m/s on speeds >= 1 cm/s)
    assert coned.min() >= np.cos(np.radians(67.5)) - 0.05
    assert np.hypot(*(q[:2] - np.asarray(goal[:2]))) < 0.05


def test_crawl_cone_must_be_a_boolean():
    with pytest.raises(ConfigError, match="crawl_cone"):
        SQPConfig(crawl_cone="yes")


def test_converged_forward_row_keeps_a_reversed_linearisation_point_feasible():
    # a plan fast along +x whose tail crawls back along -x: the crawling stages hold the
    # fast stages' direction e = +x, so e . w >= 0 there would exclude the linearisation
    # point, and with a small trust region around it the QP would be infeasible
    cfg = ControllerConfig(sqp=SQPConfig(mode="converged"))
    ctl = SQPController(cfg, (3.0, 0.0, 0.0))
    N, state = ctl.horizon, np.zeros(3)
    wbar = np.zeros((N, 3))
    wbar[:5, 0], wbar[5:, 0] = 0.5, -0.03
    xbar = ctl._rollout(state, wbar)
    sub = ctl.linearise(state, xbar, wbar, np.zeros((0, N, 2)), np.zeros(0), trust_scale=1e-3)
    np.testing.assert_allclose(sub.speed_forward[5:], -0.03, atol=1e-12)
    assert np.all(sub.speed_forward[:5] < -0.5)  # free at the fast stages
    ctl.qp.write(sub)
    result = ctl._solve(state, ctl.warm_start(xbar, wbar, cold=True))
    assert result.status.usable, result.status
    w = result.x[ctl.qp.input_slice].reshape(N, -1)
    assert np.all(w[5:, 0] >= -0.03 - 1e-3)  # no further back than the linearisation point


def _largest_error_after_arriving(cfg, goal, steps=150, settle=60):
    ctl = SQPController(cfg, goal)
    q, errors = np.zeros(3), []
    for _ in range(steps):
        r = ctl.step(q)
        q = ctl.model.step(q, r.command)
        errors.append(np.hypot(*(q[:2] - np.asarray(goal[:2]))))
    return max(errors[settle:]), ctl


TURNS = [(1.0, -1.0, np.pi), (-1.0, 1.0, 3.0), (1.0, -1.0, 2.0), (0.5, 1.5, -2.0)]
# the defaults' real-time iteration without the hold check, spelled out (the refinement
# makes every QP accurate); without the safety layer, whose first-step hold changes where
# the wandering these tests show starts
NO_LAYER = AvoidanceConfig(safety_layer=False)
ACCURATE = dict(
    sqp=SQPConfig(crawl_cone=True, rest_damping=50.0, hold_check=False),
    solver=SolverConfig(refine_eps_rel=2e-4),
    avoidance=NO_LAYER,
)


# the plain real-time iteration: OSQP's early stops, no crawl cone, no rest damping, no
# hold check
PLAIN = dict(
    sqp=SQPConfig(crawl_cone=False, rest_damping=0.0, hold_check=False),
    solver=SolverConfig(refine_eps_rel=0.0),
    avoidance=NO_LAYER,
)


@pytest.mark.parametrize("goal", TURNS[:3])
def test_hold_check_lets_a_robot_turn_on_the_spot_at_its_goal(goal):
    # without it the plain real-time iteration wanders around the goal while it turns
    free, _ = _largest_error_after_arriving(ControllerConfig(**PLAIN), goal)
    held_sqp = replace(PLAIN["sqp"], hold_check=True)
    held, ctl = _largest_error_after_arriving(ControllerConfig(**{**PLAIN, "sqp": held_sqp}), goal)
    assert free > 0.3
    assert held < 0.01
    assert ctl.hold_restarts >= 1


@pytest.mark.parametrize("goal", [g for g in TURNS if g != (-1.0, 1.0, 3.0)])
def test_rest_damping_lets_a_robot_turn_on_the_spot_at_its_goal(goal):
    # the defaults settle within 1 cm; without the rest damping the same controller
    # jumps out of the slow stages' model (accurate QPs go far from the plan) and wanders
    undamped = ControllerConfig(**{**ACCURATE, "sqp": replace(ACCURATE["sqp"], rest_damping=0.0)})
    undamped, _ = _largest_error_after_arriving(undamped, goal)
    damped, _ = _largest_error_after_arriving(ControllerConfig(**ACCURATE), goal)
    assert undamped > 0.3
    assert damped < 0.01


def test_rest_damping_leaves_one_turn_to_the_hold_check():
    # goal (-1, 1, 3.0) still wanders without the hold check (0.59 m); the hold check
    # (a default) settles it with one restart
    goal = (-1.0, 1.0, 3.0)
    free, _ = _largest_error_after_arriving(ControllerConfig(**ACCURATE), goal)
    sqp = replace(ACCURATE["sqp"], hold_check=True)
    held, ctl = _largest_error_after_arriving(ControllerConfig(**{**ACCURATE, "sqp": sqp}), goal)
    assert free > 0.3
    assert held < 0.01 and ctl.hold_restarts >= 1


def test_rest_damping_weights_only_the_stages_below_the_speed_floor():
    # mu (w - w_bar)^2 on a and b where the shifted plan is slower than the floor
    cfg = ControllerConfig(sqp=SQPConfig(rest_damping=50.0))
    ctl = SQPController(cfg, (3.0, 0.0, 0.0))
    N, state = ctl.horizon, np.zeros(3)
    wbar = np.zeros((N, 3))
    wbar[:5, 0], wbar[5:, 0] = 0.5, 0.03
    xbar = ctl._rollout(state, wbar)
    sub = ctl.linearise(state, xbar, wbar, np.zeros((0, N, 2)), np.zeros(0))
    term = sub.gauss_newton["rest_prox"]
    mu = cfg.sqp.rest_damping
    np.testing.assert_array_equal(term.weight.reshape(N, 2)[:5], 0.0)
    np.testing.assert_array_equal(term.weight.reshape(N, 2)[5:], mu)
    np.testing.assert_allclose(term.value(wbar[:, :2].reshape(-1, 1)), 0.0, atol=1e-15)
    fast = wbar.copy()
    fast[5:, 0] = 0.5  # a plan that never crawls gets no such term
    sub = ctl.linearise(state, ctl._rollout(state, fast), fast, np.zeros((0, N, 2)), np.zeros(0))
    assert "rest_prox" not in sub.gauss_newton
    # the same crawling plan: the default controller damps it, rest_damping = 0 has no term
    default = SQPController(ControllerConfig(), (3.0, 0.0, 0.0))
    assert default.config.sqp.rest_damping > 0.0
    sub = default.linearise(state, xbar, wbar, np.zeros((0, N, 2)), np.zeros(0))
    assert "rest_prox" in sub.gauss_newton
    off = SQPController(ControllerConfig(sqp=SQPConfig(rest_damping=0.0)), (3.0, 0.0, 0.0))
    assert "rest_prox" not in [block.name for block in off.qp.structure.gauss_newton]
    sub = off.linearise(state, xbar, wbar, np.zeros((0, N, 2)), np.zeros(0))
    assert "rest_prox" not in sub.gauss_newton


def test_rest_damping_must_not_be_negative():
    with pytest.raises(ConfigError, match="rest_damping"):
        SQPConfig(rest_damping=-1.0)


def test_hold_check_leaves_smooth_plans_alone():
    # a plain arrival never trips it: the run is the one without it, bit for bit
    runs = []
    for on in (False, True):
        _, ctl = _largest_error_after_arriving(
            ControllerConfig(sqp=SQPConfig(hold_check=on)), (3.0, 2.0, 1.5), steps=40, settle=0
        )
        runs.append((ctl._states.copy(), ctl._inputs.copy(), ctl.hold_restarts))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert runs[1][2] == 0


def test_hold_check_turn_must_be_positive():
    with pytest.raises(ConfigError, match="hold_check_turn"):
        SQPConfig(hold_check_turn=0.0)


@pytest.mark.parametrize("radius", [0.0, -1.0, float("nan"), True])
def test_hold_check_radius_must_be_positive_or_inf(radius):
    assert SQPConfig(hold_check_radius=float("inf")).hold_check_radius == float("inf")
    with pytest.raises(ConfigError, match="hold_check_radius"):
        SQPConfig(hold_check_radius=radius)


@pytest.mark.parametrize("public", [False, True])
def test_refine_keeps_the_first_solution_when_the_continuation_runs_out_of_iterations(public):
    # a continuation that cannot finish (max_iter = its first check) leaves the solution
    # OSQP called solved at eps_rel in place, with its status; through the compiled
    # solver and through the public interface (on a QP met without the safety layer, whose
    # first-step hold shifts the run by a step)
    obstacles = [Obstacle((2.0, 0.05), 0.5)]
    cfg = ControllerConfig(
        solver=SolverConfig(refine_eps_rel=0.0), avoidance=AvoidanceConfig(safety_layer=False)
    )
    ctl = SQPController(cfg, (4.0, 0.0, 0.0))
    q = np.zeros(3)
    for _ in range(12):
        q = ctl.model.step(q, ctl.step(q, obstacles).command)
    ctl.qp.write(ctl.subproblem(q, obstacles))
    warm = ctl.warm_start(*ctl.start_point(q))
    loose = OSQPBackend(ctl.qp, SolverConfig(eps_abs=1e-7, max_iter=25, refine_eps_rel=0.0))
    capped = OSQPBackend(ctl.qp, SolverConfig(eps_abs=1e-7, max_iter=25, refine_eps_rel=1e-9))
    if public:
        loose._ext = capped._ext = None
    a = loose.solve(warm[0].copy(), warm[1], True)
    b = capped.solve(warm[0].copy(), warm[1], True)
    assert a.status is SolveStatus.SOLVED and a.iterations == 25
    assert b.status is SolveStatus.SOLVED and b.iterations == 50  # it went on, and stopped
    np.testing.assert_array_equal(a.x, b.x)


def test_step_phases_are_non_negative_and_sum_to_the_step_time():
    ctl = SQPController(ControllerConfig(), (3.0, 0.0, 0.0))
    q = np.zeros(3)
    for _ in range(5):
        r = ctl.step(q, [Obstacle((1.5, 0.05), 0.3)])
        q = ctl.model.step(q, r.command)
        assert set(r.phases) == {"linearise", "write", "solve", "check", "rest"}
        assert all(v >= 0.0 for v in r.phases.values())
        assert r.phases["solve"] == r.solver_time
        assert sum(r.phases.values()) == pytest.approx(r.step_time, rel=1e-9, abs=1e-12)


def test_slack_and_multipliers_per_class_are_those_of_the_solution_used():
    scenario = load_scenario("swap4")
    recorded = []

    def factory(config, goal, robot_id):
        ctl = SQPController(config, goal, robot_id)
        inner = ctl.step

        def step(*args, **kwargs):
            result = inner(*args, **kwargs)
            recorded.append((ctl, result, ctl._warm))
            return result

        ctl.step = step
        return ctl

    simulate(replace(scenario, duration=3.0), controller_factory=factory)
    used = 0
    for ctl, result, warm in recorded:
        if result.fallback is not None:
            assert result.slack == {} and result.multipliers == {}
            continue
        used += 1
        x, y = warm
        for name, (rows, slack) in ctl.qp.class_rows.items():
            if not rows.size:  # a class without slots (swap4 has no obstacle): not reported
                assert name not in result.multipliers and name not in result.slack
                continue
            assert result.multipliers[name] == float(np.max(np.abs(y[rows])))
            if slack is not None:
                expected = float(np.sum(np.maximum(x[slack], 0.0)))
                assert result.slack[name] == pytest.approx(expected, rel=1e-12, abs=1e-15)
        assert set(result.multipliers) == {"robot"}
    assert used > 0 and any(r.multipliers["robot"] > 0 for _, r, _ in recorded)


def test_a_ctrl_c_that_osqp_catches_mid_solve_reaches_the_program():
    # OSQP installs its own SIGINT handler while it solves and stops "interrupted"; the
    # back-end raises SIGINT again afterwards so the program's handler still sees it
    import signal
    import threading

    slow = SolverConfig(eps_abs=1e-14, eps_rel=1e-14, max_iter=10**8, refine_eps_rel=0.0)
    ctl = SQPController(ControllerConfig(mpc=MPCConfig(horizon=400), solver=slow), (40.0, 0, 0))
    seen = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: seen.append(signum))
    timer = threading.Timer(0.1, signal.raise_signal, (signal.SIGINT,))
    try:
        timer.start()
        result = ctl.step(np.zeros(3), [Obstacle((2.0, 0.05), 0.5)])
    finally:
        timer.cancel()
        signal.signal(signal.SIGINT, previous)
    assert result.status is SolveStatus.INTERRUPTED and result.fallback is not None
    assert seen == [signal.SIGINT]
    assert np.isfinite(result.command).all()


class _MaskSpy:
    """Stands in for OSQP (``OSQPBackend._ext`` or ``_solver``): records this thread's
    signal mask when a solve starts, sends itself a Ctrl-C, then solves."""

    def __init__(self, solver):
        self._solver, self.masks = solver, []

    def solve(self, *args, **kwargs):
        import signal
        import threading

        self.masks.append(signal.pthread_sigmask(signal.SIG_BLOCK, ()))
        signal.pthread_kill(threading.get_ident(), signal.SIGINT)
        return self._solver.solve(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._solver, name)


def test_osqp_solves_with_ctrl_c_held_and_the_press_reaches_the_program_after():
    """OSQP's own SIGINT handler loses a press that lands after its last check, so every
    solve runs with SIGINT blocked in its thread (``sqp_formation.sigint.held``): the press
    meanwhile reaches the program's handler once, after the solve, which ends solved."""
    import signal

    ctl = SQPController(ControllerConfig(), (4.0, 0.0, 0.0))
    backend = ctl.backend
    name = "_ext" if backend._ext is not None else "_solver"
    spy = _MaskSpy(getattr(backend, name))
    setattr(backend, name, spy)
    seen = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: seen.append(signum))
    before = signal.pthread_sigmask(signal.SIG_BLOCK, ())
    try:
        result = ctl.step(np.zeros(3), [Obstacle((2.0, 0.05), 0.5)])
    finally:
        signal.signal(signal.SIGINT, previous)
        restored = signal.pthread_sigmask(signal.SIG_SETMASK, before)
    assert spy.masks and all(signal.SIGINT in mask for mask in spy.masks)
    assert seen == [signal.SIGINT] * len(spy.masks)  # each press once, none lost
    assert result.fallback is None  # solved, not "interrupted"
    assert restored == before  # the mask is as it was


@pytest.mark.parametrize("passes", [0, 2, 10])
def test_the_scaling_passes_reach_osqp(passes):
    config = load_scenario("obstacle").controller
    config = replace(config, solver=replace(config.solver, scaling=passes))
    ctl = SQPController(config, (4.0, 0.0, 0.0))
    assert ctl.backend._solver.settings.scaling == passes
    assert np.isfinite(ctl.step(np.zeros(3), [], [], 0).command).all()


def test_negative_scaling_is_refused():
    with pytest.raises(ConfigError, match=r"^scaling: "):
        SolverConfig(scaling=-1)

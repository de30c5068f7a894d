"""The persistent PIQP back-end on QPs from real closed loops: the same optima as Clarabel
and OSQP, duals in our row order with OSQP's signs, value-only updates equal to a fresh
setup, infeasibility reported, and a closed loop flown with it."""

import numpy as np
import piqp
import pytest

from sims.metrics import run_metrics
from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation.config import SolverConfig
from sqp_formation.controller import SQPController
from sqp_formation.errors import ConfigError, DimensionError
from sqp_formation.mpc_qp import INF
from sqp_formation.osqp_backend import OSQPBackend
from sqp_formation.piqp_backend import PIQPBackend, map_status
from sqp_formation.qpsolvers_backend import QpsolversBackend
from sqp_formation.status import SolveStatus
from tests.closed_loop_qps import capture, load

TIGHT = SolverConfig(eps_abs=1e-8, eps_rel=1e-8, max_iter=200000, refine_eps_rel=0.0, piqp_eps=1e-8)


_OSQP_SOLUTIONS: dict[int, list] = {}  # id(qp) -> OSQP's solutions in the closed loop


def _capture(name: str, settings: tuple = ()):
    """Robot 0's QP object and the values of every QP it solved in a closed loop of
    scenario ``name`` with ``settings`` (``--set`` assignments)."""
    qp, log, solutions = capture(name, settings)
    _OSQP_SOLUTIONS[id(qp)] = solutions
    return qp, [entry.values for entry in log]


@pytest.fixture(scope="module", params=["swap4", "obstacle", "pentagon"])
def captured(request):
    return _capture(request.param)


def _objective(qp, z) -> float:
    return float(0.5 * z @ qp._hessian_matvec(z) + qp.q @ z)


def test_the_split_is_fixed_structure(captured):
    qp, _ = captured
    backend = PIQPBackend(qp, TIGHT)
    equality = np.concatenate([qp.init_rows, qp.dyn_rows.ravel()])
    np.testing.assert_array_equal(backend.equality_rows, np.sort(equality))
    parts = np.concatenate([backend.equality_rows, backend.inequality_rows, backend.bound_rows])
    np.testing.assert_array_equal(np.sort(parts), np.arange(qp.m))  # each row exactly once
    # the input bounds and slack >= 0 are variable bounds, one row per variable
    expected = np.sort(np.concatenate([qp.input_rows.ravel(), qp.slack_rows]))
    np.testing.assert_array_equal(backend.bound_rows, expected)
    assert np.unique(backend.bound_variables).size == backend.bound_variables.size
    np.testing.assert_array_equal(backend.bound_variables[: qp.inputs.size], qp.inputs.ravel())


def test_matches_clarabel_on_closed_loop_qps(captured):
    qp, log = captured
    piqp_backend = PIQPBackend(qp, TIGHT)
    clarabel = QpsolversBackend(qp, TIGHT, "clarabel")
    for values in log:
        load(qp, values)
        ours = piqp_backend.solve(None, None, hessian_changed=True)
        reference = clarabel.solve(None, None, hessian_changed=True)
        assert ours.status is SolveStatus.SOLVED and reference.status is SolveStatus.SOLVED
        assert ours.primal_residual < 1e-6
        f_ref = _objective(qp, reference.x)
        assert abs(_objective(qp, ours.x) - f_ref) <= 1e-6 * max(1.0, abs(f_ref))


def test_default_settings_are_close_to_the_optimum(captured):
    qp, log = captured
    piqp_backend = PIQPBackend(qp, qp.config.solver)
    clarabel = QpsolversBackend(qp, TIGHT, "clarabel")
    gaps = {"piqp": [], "osqp": []}
    for values, theirs in zip(log, _OSQP_SOLUTIONS[id(qp)], strict=True):
        load(qp, values)
        ours = piqp_backend.solve(None, None, hessian_changed=True)
        assert ours.status is SolveStatus.SOLVED and theirs.status.usable
        assert ours.iterations <= 30
        assert ours.primal_residual <= qp.config.solver.residual_tolerance
        f_ref = _objective(qp, clarabel.solve(None, None, True).x)
        for name, solution in (("piqp", ours), ("osqp", theirs)):
            gaps[name].append(abs(_objective(qp, solution.x) - f_ref) / max(1.0, abs(f_ref)))
    # PIQP at piqp_eps (1e-6) within 5e-6 of the optimal cost on every QP (measured: 7e-7
    # at worst; at 1e-3, 1.6e-3); OSQP as the loop ran it (warm-started), for scale,
    # reaches 2 % on one
    assert max(gaps["piqp"]) <= 5e-6


def test_duals_are_in_our_row_order_with_osqp_signs(captured):
    qp, log = captured
    piqp_backend, osqp_backend = PIQPBackend(qp, TIGHT), OSQPBackend(qp, TIGHT)
    for values in log[::4]:
        load(qp, values)
        ours = piqp_backend.solve(None, None, hessian_changed=True)
        theirs = osqp_backend.solve(np.zeros(qp.n), None, hessian_changed=True)
        z, y = ours.x, ours.y
        # stationarity P z + q + A'y = 0 with our rows and signs
        gradient = qp._hessian_matvec(z) + qp.q
        scale = max(1.0, np.abs(gradient).max())
        assert np.abs(gradient + qp.A.T @ y).max() <= 1e-5 * scale
        # y > 0 only on an active upper bound, y < 0 only on an active lower bound
        Az = qp.matvec(z)
        upper_gap = np.minimum(qp.u, 1e3) - Az
        lower_gap = Az - np.maximum(qp.l, -1e3)
        assert (np.maximum(y, 0) * upper_gap).max() <= 1e-4
        assert (np.maximum(-y, 0) * lower_gap).max() <= 1e-4
        # the multiplier per constraint class, as the controller reports it, is OSQP's
        for rows, _ in qp.class_rows.values():
            if rows.size:
                assert abs(np.abs(y[rows]).max() - np.abs(theirs.y[rows]).max()) <= 1e-2


def test_update_after_setup_equals_a_fresh_setup(captured):
    qp, log = captured
    persistent = PIQPBackend(qp, qp.config.solver)
    for values in log:
        load(qp, values)
        updated = persistent.solve(None, None, hessian_changed=True)
        fresh = PIQPBackend(qp, qp.config.solver).solve(None, None, hessian_changed=True)
        assert updated.status is fresh.status is SolveStatus.SOLVED
        assert updated.iterations == fresh.iterations
        # the same factorisation up to rounding, which the interior point's last, ill-
        # conditioned iterations amplify in the multipliers: at piqp_eps 1e-6 they differ
        # by up to 2.1e-7 (swap4), and one of obstacle's by 5e-7 of its size, so atol 1e-6
        # decides; x agrees within 1e-9
        np.testing.assert_allclose(updated.x, fresh.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(updated.y, fresh.y, rtol=1e-7, atol=1e-6)


def test_an_unchanged_hessian_is_not_resent(captured):
    qp, log = captured
    backend = PIQPBackend(qp, TIGHT)
    load(qp, log[-1])
    first = backend.solve(None, None, hessian_changed=True)
    P_values = qp.P.data.copy()
    qp.P.data[:] *= 2.0  # not sent: PIQP keeps the P of the first solve
    kept = backend.solve(None, None, hessian_changed=False)
    np.testing.assert_allclose(kept.x, first.x, atol=1e-9)
    sent = backend.solve(None, None, hessian_changed=True)
    assert np.abs(sent.x - first.x).max() > 1e-6
    qp.P.data[:] = P_values


def test_an_infeasible_qp_is_primal_infeasible(captured):
    qp, log = captured
    backend = PIQPBackend(qp, qp.config.solver)
    load(qp, log[len(log) // 2])
    assert backend.solve(None, None, hessian_changed=True).status is SolveStatus.SOLVED
    # one speed-polygon row asks for 100 m/s while the input bounds allow v_max
    row = qp.speed_rows[0, 0]
    qp.l[row], qp.u[row] = 100.0, INF
    result = backend.solve(None, None, hessian_changed=True)
    assert result.status is SolveStatus.PRIMAL_INFEASIBLE
    assert not result.status.usable
    load(qp, log[len(log) // 2])  # and the next feasible QP solves again
    assert backend.solve(None, None, hessian_changed=True).status is SolveStatus.SOLVED


@pytest.mark.parametrize(
    "name, settings",
    # the obstacle scenario's QP has one slot for its one obstacle; with 4, three are empty
    [("swap4", ()), ("pentagon", ()), ("obstacle", ("max_obstacles=4",))],
)
def test_rows_without_bounds_give_no_warning_on_stderr(name, settings, capfd):
    qp, log = _capture(name, settings)
    capfd.readouterr()  # the capture's own output
    backend = PIQPBackend(qp, qp.config.solver)
    free_rows = 0
    for values in log:
        load(qp, values)
        free_rows += int(np.sum((qp.l <= -INF) & (qp.u >= INF)))
        assert backend.solve(None, None, hessian_changed=True).status is SolveStatus.SOLVED
    assert free_rows > 0  # inactive half-plane slots: PIQP would warn at every update
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_misuse_is_an_error(captured):
    qp, log = captured
    backend = PIQPBackend(qp, qp.config.solver)
    load(qp, log[0])
    row = qp.dyn_rows[0, 0]
    qp.u[row] = qp.l[row] + 1.0  # a dynamics row may not become an inequality
    with pytest.raises(DimensionError, match="not an equality"):
        backend.solve(None, None, hessian_changed=True)
    load(qp, log[0])
    qp.A.data[backend._bound_position[0]] = 2.0
    with pytest.raises(DimensionError, match="coefficient 1"):
        backend.solve(None, None, hessian_changed=True)
    load(qp, log[0])


def test_every_piqp_status_has_ours():
    expected = {
        "PIQP_SOLVED": SolveStatus.SOLVED,
        "PIQP_MAX_ITER_REACHED": SolveStatus.MAX_ITER,
        "PIQP_PRIMAL_INFEASIBLE": SolveStatus.PRIMAL_INFEASIBLE,
        "PIQP_DUAL_INFEASIBLE": SolveStatus.DUAL_INFEASIBLE,
        "PIQP_NUMERICS": SolveStatus.NUMERICAL_ERROR,
        "PIQP_UNSOLVED": SolveStatus.UNSOLVED,
        "PIQP_INVALID_SETTINGS": SolveStatus.SOLVER_ERROR,
    }
    assert set(piqp.Status.__members__) == set(expected)
    for name, member in piqp.Status.__members__.items():
        assert map_status(member) is expected[name]
        assert map_status(int(member.value)) is expected[name]
    assert map_status(12345) is SolveStatus.UNSOLVED


def test_max_iter_is_a_status_not_an_error(captured):
    qp, log = captured
    backend = PIQPBackend(qp, SolverConfig(piqp_eps=1e-9, max_iter=2))
    load(qp, log[-1])
    result = backend.solve(None, None, hessian_changed=True)
    assert result.status is SolveStatus.MAX_ITER and result.iterations == 2


def test_swap4_flies_with_piqp_like_with_osqp():
    metrics = {}
    for backend in (OSQPBackend, PIQPBackend):
        scenario = load_scenario("swap4")
        log = simulate(
            scenario,
            controller_factory=lambda config, goal, i, backend=backend: SQPController(
                config, goal, i, backend=backend
            ),
        )
        assert not np.any(log.fallbacks)
        metrics[backend.name] = run_metrics(log, scenario.controller.mpc.input_weight)
    o, p = metrics["osqp"], metrics["piqp"]
    assert o["reached"] and p["reached"]
    assert o["collisions"] == p["collisions"] == 0
    path = o["mean_path_length_m"]
    assert abs(p["mean_path_length_m"] - path) <= 0.02 * path


def test_the_robot_centred_qp_gives_the_same_optimum(captured):
    qp, log = captured
    world, centred = PIQPBackend(qp, TIGHT), PIQPBackend(qp, TIGHT)
    for values in log[::5]:
        load(qp, values)
        reference = world.solve(None, None, hessian_changed=True)
        offset = qp.origin_offset(qp.l[qp.init_rows[:2]])  # the measured position
        with qp.shifted(offset):
            shifted = centred.solve(None, None, hessian_changed=True)
        assert shifted.status is SolveStatus.SOLVED
        z = shifted.x + offset  # back in world coordinates
        f_ref = _objective(qp, reference.x)
        assert abs(_objective(qp, z) - f_ref) <= 1e-6 * max(1.0, abs(f_ref))
        Az = qp.matvec(z)
        assert max(0.0, float(np.max(np.maximum(qp.l - Az, Az - qp.u)))) <= 1e-6


def test_piqp_eps_sets_piqps_tolerances_and_eps_abs_does_not():
    qp, _ = _capture("obstacle")
    backend = PIQPBackend(qp, SolverConfig(eps_abs=1e-2, eps_rel=1e-2, piqp_eps=3e-6))
    s = backend._solver.settings
    assert s.eps_abs == s.eps_rel == s.eps_duality_gap_abs == s.eps_duality_gap_rel == 3e-6
    with pytest.raises(ConfigError, match="piqp_eps"):
        SolverConfig(piqp_eps=0.0)


def test_the_real_time_iteration_with_piqp_is_within_5_percent_where_robots_arrive():
    """``compare swap4 --solver piqp``'s samples at steps 2 and 42 (robots about to arrive).
    At OSQP's tolerance (1e-3) PIQP's plan for robot 0 at step 42 turned its direction of
    travel by up to 3.18 rad between stages: a true cost 9 x the reference's, for a QP
    objective 0.03 % above the QP's optimum (Clarabel's), so the linearised cost hardly
    charges that turn. At ``piqp_eps`` every sampled plan is within 5 %."""
    from sims.compare import open_loop

    rows = open_loop(load_scenario("swap4").with_solver("piqp"), every=40, samples=2)
    assert len(rows) == 8
    solved = [row for row in rows if row["reference"]["status"] == "solved"]
    assert len(solved) >= 6
    for row in solved:
        assert row["rti"]["cost_gap"] < 0.05, row

"""OSQP, then PIQP on the QPs OSQP has not solved within ``handover_iterations``: on the
QPs of real closed loops, replayed with their warm starts, a QP OSQP solves is OSQP's
answer bit for bit, every other is PIQP's; time limits, interrupts, failing and raising
PIQP solves keep OSQP's answer; a closed loop flies with it."""

import dataclasses

import numpy as np
import pytest

from sims.metrics import run_metrics
from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation import ControllerConfig, Obstacle, SQPController
from sqp_formation.config import SolverConfig
from sqp_formation.errors import ConfigError, DimensionError
from sqp_formation.handover_backend import HandoverBackend
from sqp_formation.osqp_backend import OSQPBackend
from sqp_formation.piqp_backend import PIQPBackend
from sqp_formation.status import SolveStatus
from tests.closed_loop_qps import capture, load


@pytest.fixture(scope="module", params=["swap4", "pentagon"])
def captured(request):
    qp, log, _ = capture(request.param)
    return qp, log


def test_solved_qps_are_osqps_and_the_others_piqps(captured):
    qp, log = captured
    settings = qp.config.solver  # hand-over after 50 ADMM iterations (the default)
    handover = HandoverBackend(qp, settings)
    osqp_alone = OSQPBackend(qp, dataclasses.replace(settings, max_iter=50))
    piqp_alone = PIQPBackend(qp, settings)
    handed, piqp_p_current = 0, False
    for values, warm_x, warm_y, hessian in log:
        load(qp, values)
        ours = handover.solve(warm_x, warm_y, hessian)
        osqp = osqp_alone.solve(warm_x, warm_y, hessian)
        piqp_p_current &= not hessian
        if osqp.status is SolveStatus.SOLVED:
            np.testing.assert_array_equal(ours.x, osqp.x)
            np.testing.assert_array_equal(ours.y, osqp.y)
            assert ours.iterations == osqp.iterations
            continue
        handed += 1
        piqp = piqp_alone.solve(None, None, not piqp_p_current)
        piqp_p_current = True
        assert piqp.status.usable
        np.testing.assert_array_equal(ours.x, piqp.x)
        np.testing.assert_array_equal(ours.y, piqp.y)
        assert ours.iterations == osqp.iterations + piqp.iterations
    assert handed == handover.handovers == handover.piqp_answers
    assert 0 < handed < len(log)  # both paths taken (swap4: 18 of 48, pentagon: 3 of 62)


def test_piqp_gets_the_hessian_that_changed_while_osqp_solved(captured):
    """A hand-over after QPs OSQP solved alone sends PIQP the Hessian of now: its answer
    is the one of a PIQP set up afresh on this QP (formation terms rewrite P)."""
    qp, log = captured
    handover = HandoverBackend(qp, qp.config.solver)
    compared = 0
    for values, warm_x, warm_y, hessian in log:
        load(qp, values)
        before = handover.handovers
        ours = handover.solve(warm_x, warm_y, hessian)
        if handover.handovers == before or ours.status is not SolveStatus.SOLVED:
            continue
        fresh = PIQPBackend(qp, qp.config.solver).solve(None, None, True)
        scale = max(1.0, np.abs(fresh.x).max())
        assert np.abs(ours.x - fresh.x).max() <= 1e-8 * scale
        compared += 1
    assert compared > 0


def _one_hard_qp(captured):
    """Load the first QP of the log that OSQP does not solve within 25 iterations."""
    qp, log = captured
    settings = dataclasses.replace(qp.config.solver, handover_iterations=25)
    for values, warm_x, warm_y, _hessian in log:
        load(qp, values)
        if (
            OSQPBackend(qp, dataclasses.replace(settings, max_iter=25))
            .solve(warm_x, warm_y, True)
            .status
            is not SolveStatus.SOLVED
        ):
            return qp, settings, warm_x, warm_y
    pytest.fail("no QP of the closed loop needs more than 25 ADMM iterations")


def test_a_piqp_that_raises_or_fails_leaves_osqps_answer(captured, monkeypatch):
    qp, settings, warm_x, warm_y = _one_hard_qp(captured)
    osqp = OSQPBackend(qp, dataclasses.replace(settings, max_iter=25)).solve(warm_x, warm_y, True)

    def raises(self, *args):
        raise RuntimeError("PIQP failed")

    def fails(self, *args):
        return dataclasses.replace(osqp, status=SolveStatus.NUMERICAL_ERROR, x=osqp.x * np.nan)

    for broken, piqp_iterations in ((raises, 0), (fails, osqp.iterations)):
        monkeypatch.setattr(PIQPBackend, "solve", broken)
        backend = HandoverBackend(qp, settings)
        ours = backend.solve(warm_x, warm_y, True)
        assert backend.handovers == 1 and backend.piqp_answers == 0
        assert ours.status is osqp.status
        np.testing.assert_array_equal(ours.x, osqp.x)
        assert ours.iterations == osqp.iterations + piqp_iterations  # PIQP's work counted


def test_a_piqp_that_finds_the_structure_broken_raises(captured, monkeypatch):
    qp, settings, warm_x, warm_y = _one_hard_qp(captured)

    def broken(self, *args):
        raise DimensionError("a variable-bound row of A no longer has coefficient 1")

    monkeypatch.setattr(PIQPBackend, "solve", broken)
    with pytest.raises(DimensionError):
        HandoverBackend(qp, settings).solve(warm_x, warm_y, True)


def _patched_osqp(monkeypatch, answer, statuses, solver_time=None):
    """OSQPBackend.solve returning ``answer`` with the next of ``statuses`` each call."""
    queue = list(statuses)

    def solve(self, *args):
        status = queue.pop(0)
        time = answer.solver_time if solver_time is None else solver_time
        return dataclasses.replace(answer, status=status, solver_time=time)

    monkeypatch.setattr(OSQPBackend, "solve", solve)


def test_a_time_limit_or_an_interrupt_ends_the_solve(captured, monkeypatch):
    qp, settings, warm_x, warm_y = _one_hard_qp(captured)
    answer = OSQPBackend(qp, settings).solve(warm_x, warm_y, True)
    backend = HandoverBackend(qp, settings)  # no time limit
    _patched_osqp(monkeypatch, answer, [SolveStatus.TIME_LIMIT, SolveStatus.INTERRUPTED])
    assert backend.solve(warm_x, warm_y, True).status is SolveStatus.TIME_LIMIT
    assert backend.solve(warm_x, warm_y, True).status is SolveStatus.INTERRUPTED
    assert backend.handovers == 0
    # under a time limit: no hand-over once OSQP has used it up, one while time is left
    limited = HandoverBackend(qp, dataclasses.replace(settings, time_limit=0.5))
    _patched_osqp(monkeypatch, answer, [SolveStatus.MAX_ITER], solver_time=0.5)
    assert limited.solve(warm_x, warm_y, True).status is SolveStatus.MAX_ITER
    assert limited.handovers == 0
    _patched_osqp(monkeypatch, answer, [SolveStatus.MAX_ITER], solver_time=0.1)
    assert limited.solve(warm_x, warm_y, True).status is SolveStatus.SOLVED
    assert limited.handovers == limited.piqp_answers == 1


def test_piqp_gets_a_hessian_rewritten_while_osqp_solved(captured, monkeypatch):
    """Hand-over, then a QP OSQP solves with a new P, then a hand-over whose own flag says
    P is unchanged: PIQP must still get the new P (its answer is a fresh PIQP's)."""
    qp, settings, warm_x, warm_y = _one_hard_qp(captured)
    answer = OSQPBackend(qp, settings).solve(warm_x, warm_y, True)
    backend = HandoverBackend(qp, settings)
    _patched_osqp(monkeypatch, answer, [SolveStatus.MAX_ITER, SolveStatus.SOLVED] * 2)
    before = backend.solve(warm_x, warm_y, True).x
    qp.P.data *= 4.0  # still convex; a different optimum
    backend.solve(warm_x, warm_y, True)  # OSQP "solves": PIQP does not see this P
    ours = backend.solve(warm_x, warm_y, False)
    assert backend.handovers == 2
    fresh = PIQPBackend(qp, settings).solve(None, None, True)
    scale = max(1.0, np.abs(fresh.x).max())
    assert np.abs(fresh.x - before).max() > 1e-3 * scale  # the new P moves the optimum
    assert np.abs(ours.x - fresh.x).max() <= 1e-8 * scale


def test_piqp_runs_at_piqp_eps_and_osqp_at_eps_abs(captured):
    qp, _ = captured
    settings = SolverConfig(eps_abs=2e-3, eps_rel=2e-3, piqp_eps=3e-6)
    backend = HandoverBackend(qp, settings)
    s = backend.piqp._solver.settings
    assert s.eps_abs == s.eps_rel == s.eps_duality_gap_abs == s.eps_duality_gap_rel == 3e-6
    assert backend.osqp._solver.settings.eps_abs == 2e-3


def test_handover_iterations_is_validated():
    with pytest.raises(ConfigError, match="handover_iterations"):
        SolverConfig(handover_iterations=0)


def test_swap4_flies_with_the_handover_like_with_osqp():
    metrics = {}
    for backend in ("osqp", "osqp+piqp"):
        scenario = load_scenario("swap4").with_solver(backend)
        log = simulate(scenario)
        assert not np.any(log.fallbacks)
        metrics[backend] = run_metrics(log, scenario.controller.mpc.input_weight)
    o, h = metrics["osqp"], metrics["osqp+piqp"]
    assert o["reached"] and h["reached"]
    assert o["collisions"] == h["collisions"] == 0
    path = o["mean_path_length_m"]
    assert abs(h["mean_path_length_m"] - path) <= 0.02 * path


def test_an_infeasible_qp_is_reported_infeasible_after_the_handover():
    """A robot inside a hard obstacle: OSQP stops at its cap (max_iter_reached), PIQP's
    interior point finds the QP infeasible, and that verdict is the step's status and
    counted in infeasible_qps, as with either solver alone (before: max_iter_reached, 0)."""
    replace = dataclasses.replace
    base = ControllerConfig()
    hard = replace(base.relaxation.obstacle, mode="hard")
    statuses = {}
    for backend in ("osqp", "piqp", "osqp+piqp"):
        cfg = replace(
            base,
            solver=replace(base.solver, backend=backend),
            relaxation=replace(base.relaxation, obstacle=hard),
        )
        result = SQPController(cfg, (4.0, 0.0, 0.0)).step(np.zeros(3), [Obstacle((0.1, 0.0), 0.4)])
        assert result.fallback is not None
        statuses[backend] = (result.status, result.infeasible_qps)
    assert statuses["osqp+piqp"] == (SolveStatus.PRIMAL_INFEASIBLE, 1), statuses
    assert statuses["piqp"] == statuses["osqp+piqp"]

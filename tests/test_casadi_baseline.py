"""The CasADi/IPOPT baseline (``sims.casadi_baseline``): the reference's NLP, solved by IPOPT."""

import json
import sys

import numpy as np
import pytest

pytest.importorskip("casadi")

from sims import cli
from sims.casadi_baseline import CasadiController, RowSlots
from sims.compare import _copy_state, _without_layer
from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation import truth
from sqp_formation.controller import SQPController
from sqp_formation.problem import gather
from sqp_formation.reference import ReferenceController
from sqp_formation.reference.initial_guess import untangle_rest
from sqp_formation.reference.rows import build_rows
from sqp_formation.reference.transcriptions import MultipleShooting
from sqp_formation.status import SolveStatus

COST_RTOL = 2e-5
"""Relative difference of the true cost allowed between the two solvers' plans (measured:
at most 1e-7 here, 2.1e-6 on 32 swap4 problems; SLSQP stops at a relative 1e-9 change)."""
VIOLATION_ATOL = 1e-6
"""m: how much more true constraint violation the CasADi plan may have."""


def _reference_nlp(driver, reference, state, obstacles, messages, k):
    """The reference's NLP of this step and its initial guess, built as its ``_solve``."""
    _copy_state(driver, reference)
    config = reference.config
    gathered = gather(reference, state, obstacles, messages, k)
    X0, U0 = reference._initial_guess(state)
    problem = reference._problem(gathered, X0)
    cost = truth.make_cost(config, reference.goal, reference._last_command, problem.formation)
    rows = build_rows(config, problem, state, reference.nu)
    nlp = MultipleShooting(config, reference.model, state, cost, rows)
    return nlp, nlp.pack(X0, untangle_rest(cost, X0, U0, config.mpc.speed_floor))


def _probe_swap2(steps: set[int], **casadi_options) -> list[dict]:
    """Swap2 at N = 10 driven by the convex controller; at ``steps`` each robot's problem
    (state, messages, previous plan, last command) goes unchanged to the reference and
    to the CasADi controller, both without the safety layer. Returns per probe the true
    cost and violations of both plans and the number of robot rows."""
    scenario = load_scenario("swap2").with_overrides(horizon=10)
    unlayered = _without_layer(scenario).controller
    goals = [r.goal for r in scenario.robots]
    reference = [ReferenceController(unlayered, g, i) for i, g in enumerate(goals)]
    casadi = [CasadiController(unlayered, g, i, **casadi_options) for i, g in enumerate(goals)]
    probes: list[dict] = []

    class Driver(SQPController):
        def step(self, state, obstacles=(), messages=(), k=None):
            kk = self._k if k is None else k
            if kk in steps:
                i, state = self.robot_id, np.asarray(state, dtype=float)
                probe = {
                    "rows": 0,
                    "nlp": _reference_nlp(self, reference[i], state, obstacles, messages, kk),
                }
                for name, ctl in (("reference", reference[i]), ("casadi", casadi[i])):
                    _copy_state(self, ctl)
                    problem = ctl.problem(state, obstacles, messages, kk)
                    result = ctl.step(state, obstacles, messages, kk)
                    probe[name] = {
                        "status": result.status,
                        "cost": truth.nonlinear_cost(
                            unlayered,
                            ctl.goal,
                            result.plan_states,
                            result.plan_inputs,
                            self._last_command,
                            problem.formation,
                        ),
                        "violation": max(
                            truth.violations(
                                unlayered,
                                result.plan_states,
                                problem.centres,
                                problem.radii,
                                problem.robots,
                            ).values()
                        ),
                    }
                    probe[name]["plan"] = result.plan_states
                    if problem.robots is not None:
                        probe["rows"] = int(np.count_nonzero(problem.robots.active))
                probes.append(probe)
            return super().step(state, obstacles, messages, k)

    simulate(scenario, controller_factory=Driver)
    return probes


def test_the_casadi_nlp_is_the_references_same_cost_no_more_violation():
    probes = _probe_swap2({4, 9})  # step 9: the robots' rows against each other are active
    assert len(probes) == 4
    assert any(p["rows"] > 0 for p in probes)
    for p in probes:
        ref, cas = p["reference"], p["casadi"]
        assert ref["status"].usable and cas["status"] is SolveStatus.SOLVED
        assert abs(cas["cost"] - ref["cost"]) <= COST_RTOL * abs(ref["cost"]), p
        assert cas["violation"] <= ref["violation"] + VIOLATION_ATOL, p


def test_the_casadi_graph_evaluates_to_the_reference_nlp_objective_and_rows():
    rng = np.random.default_rng(3)
    probes = _probe_swap2({4, 9})
    for p in probes:
        nlp, z0 = p["nlp"]
        program = CasadiController(nlp.config, (2.0, 0.0, 0.0)).program
        assert nlp.m > 0 and nlp.rows.slacks > 0  # robot rows with their slacks
        for z in (z0, z0 + 0.3 * rng.standard_normal(z0.size)):
            z = np.clip(z, nlp.lower, nlp.upper)
            objective, dynamics, rows = program.evaluate(nlp, z)
            assert objective == pytest.approx(nlp.objective(z), rel=1e-12)
            np.testing.assert_allclose(dynamics, nlp.dynamics(z), atol=1e-12)
            np.testing.assert_allclose(rows, nlp.inequalities(z), atol=1e-12)


def test_a_graph_with_too_few_slots_grows_and_solves_the_same_nlp():
    probes = _probe_swap2({9}, slots=RowSlots(0, 0, 0), warm_start_multipliers=False)
    assert all(p["rows"] > 0 for p in probes)
    for p in probes:
        ref, cas = p["reference"], p["casadi"]
        assert abs(cas["cost"] - ref["cost"]) <= COST_RTOL * abs(ref["cost"]), p


def test_closed_loop_swap2_reaches_with_finite_commands_inside_the_bounds():
    scenario = load_scenario("swap2").with_overrides(horizon=10)
    results, controllers = [], []

    def factory(config, goal, robot_id):
        controller = CasadiController(config, goal, robot_id)
        inner = controller.step
        controllers.append(controller)

        def step(*args, **kwargs):
            results.append(inner(*args, **kwargs))
            return results[-1]

        controller.step = step
        return controller

    log = simulate(scenario, controller_factory=factory)
    assert log.reached_step is not None
    commands = np.array([r.command for r in results])
    assert np.all(np.isfinite(commands)) and np.all(np.isfinite(log.states))
    lo, hi = controllers[0].u_min, controllers[0].u_max
    assert np.all(commands >= lo) and np.all(commands <= hi)
    assert all(r.fallback is None and r.status.usable for r in results)
    assert np.median([r.qp_iterations for r in results]) >= 2  # IPOPT iterated


def test_a_failed_ipopt_solve_falls_back_without_nan():
    config = load_scenario("swap2").with_overrides(horizon=10).controller
    controller = CasadiController(config, (2.0, 0.0, 0.0), maxiter=1)
    state = np.array([-2.0, 0.05, 0.0])
    first = controller.step(state)  # no plan yet: no recovery, braking
    assert first.status is SolveStatus.MAX_ITER and first.fallback is not None
    second = controller.step(controller.model.step(state, first.command))
    assert second.status is SolveStatus.MAX_ITER and second.recovered is False
    for result in (first, second):
        assert np.all(np.isfinite(result.command)) and np.all(np.isfinite(result.plan_states))


def test_bench_baseline_through_the_cli_writes_the_ratio(tmp_path, capsys):
    path = tmp_path / "b.json"
    argv = ["bench", "swap2", "--horizon", "10", "--repeats", "1", "--baseline", "casadi"]
    assert cli.main([*argv, "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "casadi" in out and "x ours" in out
    record = json.loads(path.read_text())
    ours, theirs = record["results"][0], record["baselines"][0]
    assert theirs["solver"] == "casadi" and theirs["samples"] > 0
    ratio = theirs["step_time_ms"]["median"] / ours["step_time_ms"]["median"]
    assert theirs["ratio_step_median"] == pytest.approx(ratio)  # the ratio reported is
    # the ratio of the medians reported; how large it is is the benchmark's to say


def test_bench_baseline_without_casadi_is_one_line_exit_2(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "casadi", None)  # import casadi raises ImportError
    argv = ["bench", "swap2", "--horizon", "10", "--repeats", "1", "--baseline", "casadi"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sqp-formation: error: baseline:")
    assert "casadi" in err[0]

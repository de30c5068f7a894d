"""Convex against nonlinear: ``sqp-formation compare SCENARIO``.

(a) Open loop, on identical inputs. The scenario runs in closed loop with the convex
controller in real-time iteration (the *driver*). At sampled steps every robot's problem —
its measured state, the obstacles, the messages it received, its previous plan and last
command — is handed unchanged to three solvers: the convex controller in real-time
iteration (one QP, the scenario's solver settings), the convex controller iterated to
convergence (``CONVERGED``, its QPs solved by Clarabel), and the nonlinear reference
(SLSQP). Each solution is scored on the *true* nonlinear cost
(``truth.nonlinear_cost``, phi blended into the previous stage's below the speed floor,
where it is undefined) and the true constraints (``truth.violations``, with the
reference's own constraint set), and the largest distance between the convex and
the reference predicted positions is recorded. The three probes run without the safety
layer (``AvoidanceConfig.safety_layer``): it changes the flown first step after the
optimiser, so with it the rows would compare the layer's re-rolled plans instead of the
optimisers' solutions. The driver keeps the scenario's setting.

(b) Closed loop: the whole scenario with each controller, each with the scenario's safety
layer setting.
"""

import copy
from dataclasses import replace

import numpy as np

from sims.metrics import run_metrics
from sims.scenario import Scenario
from sims.simulator import obstacles_at, simulate
from sqp_formation import truth
from sqp_formation.config import SQPConfig
from sqp_formation.controller import SQPController
from sqp_formation.reference import ReferenceController

CONVERGED = SQPConfig(mode="converged", max_iterations=50, tolerance=1e-6, trust_region=0.5)
CONVERGED_SOLVER = {"backend": "clarabel", "eps_abs": 1e-8, "eps_rel": 1e-8}
"""The converged setting's QPs go to Clarabel (interior point, through qpsolvers) at 1e-8:
the column measures the convexification's fixed point, and OSQP's ADMM does not reach
1e-6 within 20000 iterations on some stiff formation QPs (S0 = 3000), whose failed solves
then end the SQP early (pentagon, step 2: 1.1 % above the reference)."""


def _variant(scenario: Scenario, converged: bool) -> Scenario:
    c = scenario.controller
    solver = replace(c.solver, **CONVERGED_SOLVER) if converged else c.solver
    sqp = CONVERGED if converged else c.sqp
    return replace(scenario, controller=replace(c, solver=solver, sqp=sqp))


def _without_layer(scenario: Scenario) -> Scenario:
    """``scenario`` with the safety layer off (the open-loop probes)."""
    c = scenario.controller
    avoidance = replace(c.avoidance, safety_layer=False)
    return replace(scenario, controller=replace(c, avoidance=avoidance))


def _copy_state(source: SQPController, target) -> None:
    """Give ``target`` the driver's memory: plan, last command, last message, step."""
    target._last_command = source._last_command.copy()
    target._sent = source._sent
    target._k = source._k
    target._formation = dict(source._formation)
    target.set_goal(source.goal)
    if source._states is None:
        return
    target._states = source._states.copy()
    if isinstance(target, SQPController):
        target._inputs = source._inputs.copy()
        target._warm = None if source._warm is None else copy.deepcopy(source._warm)
    else:  # the reference keeps its plan in the model's inputs
        target._inputs = source._model_inputs(source._states, source._inputs)


def open_loop(scenario: Scenario, every: int = 8, samples: int = 6) -> list[dict]:
    """Hand sampled steps of a driver run to the three controllers (see the module doc).

    Every ``every`` steps (from step 2), up to ``samples`` times, each robot's problem is
    solved by all three before the driver solves it and moves on.
    """
    unlayered = _without_layer(scenario)
    conv = _variant(unlayered, converged=True)
    goals = [r.goal for r in scenario.robots]
    probes = {
        "rti": [SQPController(unlayered.controller, g, i) for i, g in enumerate(goals)],
        "converged": [SQPController(conv.controller, g, i) for i, g in enumerate(goals)],
        "reference": [ReferenceController(unlayered.controller, g, i) for i, g in enumerate(goals)],
    }
    rows: list[dict] = []

    def picked(k: int) -> bool:
        """Step k is one of 2, 2 + every, ... (``samples`` of them; tested, not listed, so
        a huge ``samples`` costs nothing)."""
        return k >= 2 and (k - 2) % every == 0 and (k - 2) // every < samples

    class Driver(SQPController):
        """The real-time-iteration controller of the driver run, probing picked steps."""

        def step(self, state, obstacles=(), messages=(), k=None):
            kk = self._k if k is None else k
            if picked(kk) and self._states is not None:
                rows.append(_probe(self, probes, kk, np.array(state), obstacles, messages))
            return super().step(state, obstacles, messages, k)

    simulate(scenario, controller_factory=Driver)
    return rows


def _probe(driver, probes, k, state, obstacles, messages) -> dict:
    i = driver.robot_id
    cfg = driver.config
    reference = probes["reference"][i]
    _copy_state(driver, reference)
    problem = reference.problem(state, obstacles, messages, k)
    row = {"step": int(k), "robot": int(i)}
    plans = {}
    for name in ("rti", "converged", "reference"):
        ctl = probes[name][i]
        _copy_state(driver, ctl)
        result = ctl.step(state, obstacles, messages, k)
        plans[name] = result
        last = driver._last_command
        cost = truth.nonlinear_cost(
            cfg,
            driver.goal,
            result.plan_states,
            result.plan_inputs,
            last,
            problem.formation,
            rest_speed=cfg.mpc.speed_floor,
        )
        viol = truth.violations(
            cfg, result.plan_states, problem.centres, problem.radii, problem.robots
        )
        row[name] = {
            "cost": float(cost),
            "violation_m": float(max(viol["obstacle"], viol["map"], viol["robot"])),
            "status": result.status.value,
            "fallback": result.fallback,
            "step_ms": 1e3 * result.step_time,
            "sqp_iterations": int(result.sqp_iterations),
        }
    ref = plans["reference"].plan_states[:, :2]
    for name in ("rti", "converged"):
        gap = np.linalg.norm(plans[name].plan_states[:, :2] - ref, axis=1).max()
        row[name]["max_distance_to_reference_m"] = float(gap)
        rc = row["reference"]["cost"]
        row[name]["cost_gap"] = (row[name]["cost"] - rc) / max(abs(rc), 1e-9)
    return row


def closed_loop(scenario: Scenario) -> tuple[dict[str, dict], dict]:
    """Metrics (and the run logs) of the whole scenario with each controller."""
    out, logs = {}, {}
    runs = {
        "rti": (scenario, None),
        "converged": (_variant(scenario, converged=True), None),
        "reference": (scenario, ReferenceController),
    }
    for name, (sc, factory) in runs.items():
        log = simulate(sc, controller_factory=factory)
        out[name] = run_metrics(log, sc.controller.mpc.input_weight)
        logs[name] = log
    return out, logs


def plot_comparison(rows: list[dict], logs: dict, path: str) -> None:
    """Cost gap to the reference per sampled problem, and the closed-loop paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.8))
    for name, marker in (("rti", "o"), ("converged", "s")):
        gaps = [100 * r[name]["cost_gap"] for r in rows]
        ax1.plot(range(len(rows)), gaps, marker, label=name, alpha=0.8)
    ax1.axhline(0, color="black", linewidth=0.8)
    ax1.set_xlabel("sampled problem (step, robot)")
    ax1.set_ylabel("true cost above the reference (%)")
    ax1.set_title("open loop: convex solutions on the true nonlinear cost")
    ax1.legend()
    ax1.grid(alpha=0.3)
    styles = {"rti": "-", "converged": "--", "reference": ":"}
    for name, log in logs.items():
        for m in range(log.n_robots):
            p = log.states[:, m, :2]
            ax2.plot(p[:, 0], p[:, 1], styles[name], color=f"C{m}", label=name if m == 0 else None)
    ax2.set_aspect("equal")
    ax2.set_xlabel("x (m)")
    ax2.set_ylabel("y (m)")
    ax2.set_title("closed loop: paths (colour = robot)")
    ax2.legend()
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def summarise(rows: list[dict], loops: dict[str, dict]) -> dict:
    """The numbers the acceptance asks for, over all sampled problems."""
    ok = [r for r in rows if r["reference"]["status"] in ("solved", "solved_inaccurate")]
    summary = {"samples": len(rows), "reference_solved": len(ok)}
    for name in ("rti", "converged"):
        gaps = np.array([r[name]["cost_gap"] for r in ok]) if ok else np.zeros(0)
        summary[name] = {
            "cost_gap_median": float(np.median(gaps)) if gaps.size else None,
            "cost_gap_max": float(np.max(gaps)) if gaps.size else None,
            "violation_max_m": max((r[name]["violation_m"] for r in rows), default=0.0),
            "max_distance_to_reference_m": max(
                (r[name]["max_distance_to_reference_m"] for r in rows), default=0.0
            ),
        }
    ref_path = loops["reference"]["mean_path_length_m"]
    for name in ("rti", "converged"):
        summary[name]["closed_loop_path_gap"] = (
            loops[name]["mean_path_length_m"] - ref_path
        ) / ref_path
    summary["speed_ratio_reference_over_rti"] = (
        loops["reference"]["step_time_ms"]["median"] / loops["rti"]["step_time_ms"]["median"]
    )
    return summary


__all__ = ["closed_loop", "obstacles_at", "open_loop", "summarise"]

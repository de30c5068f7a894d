"""Control-step benchmark: closed-loop runs, all robot-steps timed.

The control-step time is the wall time of the controller's ``step`` (everything: gathering,
linearising, writing values, the solver, checks, the epilogue); the solver time is the wall
time inside the solver library's calls for that step (value update with its numeric
refactorisation, warm start and iterations). Both are measured in the same run, so their
ratio is the Python overhead factor. For the QP controller each step is also split into
its phases (``StepResult.phases``): linearise, write, solve, check and the rest; "outside"
is everything but the solver (step time minus solver time).
"""

import os
import platform
import resource
import time

import numpy as np

from sims.metrics import summary_stats
from sims.scenario import Scenario
from sims.simulator import simulate
from sqp_formation.controller import SQPController

PHASES = ("linearise", "write", "solve", "check", "rest")


def bench_scenario(scenario: Scenario, repeats: int = 5, workers: int = 1) -> dict:
    """Run ``scenario`` ``repeats`` times; statistics over every robot-step of all runs.

    Parameters
    ----------
    scenario : the scenario, with its controller configuration (horizon, solver)
    repeats : closed-loop runs; their robot-steps are pooled
    workers : processes stepping the robots (``simulate(workers=...)``); with more than
        one the step and solver times come from the run logs and the phases are not
        measured (NaN: the results stay in the workers)
    """
    step, solver, phases = [], [], {name: [] for name in PHASES}
    wall = simulated = 0.0

    def factory(config, goal, robot_id):
        controller = SQPController(config, goal, robot_id)
        inner = controller.step

        def timed_step(*args, **kwargs):
            result = inner(*args, **kwargs)
            step.append(result.step_time)
            solver.append(result.solver_time)
            for name in PHASES:
                phases[name].append(result.phases.get(name, np.nan))
            return result

        controller.step = timed_step
        return controller

    for _ in range(repeats):
        started = time.perf_counter()
        if workers == 1:
            log = simulate(scenario, controller_factory=factory)
        else:
            log = simulate(scenario, workers=workers)  # times over the robot-steps that ran
            step.extend(log.step_time)
            solver.extend(log.solver_time)
            for name in PHASES:
                phases[name].extend(np.full(log.step_time.size, np.nan))
        wall += time.perf_counter() - started
        simulated += float(log.times[-1])
    step_s, solver_s = np.array(step), np.array(solver)
    st, so = summary_stats(step_s), summary_stats(solver_s)
    return {
        "scenario": scenario.name,
        "solver": scenario.controller.solver.backend,
        "horizon": scenario.controller.mpc.horizon,
        "robots": len(scenario.robots),
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "samples": int(step_s.size),
        "step_time_ms": st,
        "solver_time_ms": so,
        "outside_solver_ms": summary_stats(step_s - solver_s),
        "phases_ms": {name: summary_stats(values) for name, values in phases.items()},
        "overhead_ratio_median": st["median"] / so["median"],
        "workers": workers,
        "wall_per_simulated_s": wall / simulated if simulated > 0 else float("nan"),
    }


def table(rows: list[dict]) -> str:
    """The terminal table: one line per setting, then its phases."""
    head = (
        f"{'scenario':<18}{'M':>4}{'N':>4}{'step med':>10}{'step p95':>10}{'step p99':>10}"
        f"{'solver med':>11}{'solver p95':>11}{'outside':>9}{'ratio':>7}"
        "   (ms per robot-step; outside = step - solver, median; ratio = step/solver medians)"
    )
    lines = [head]
    for r in rows:
        st, so = r["step_time_ms"], r["solver_time_ms"]
        lines.append(
            f"{r['scenario']:<18}{r['robots']:>4}{r['horizon']:>4}{st['median']:>10.3f}"
            f"{st['p95']:>10.3f}{st['p99']:>10.3f}{so['median']:>11.3f}{so['p95']:>11.3f}"
            f"{r['outside_solver_ms']['median']:>9.3f}{r['overhead_ratio_median']:>7.2f}"
        )
        wall = f"wall {r['wall_per_simulated_s']:.2f} s per simulated second"
        if _has_phases(r):
            parts = ", ".join(
                f"{name} {p['median']:.3f}/{p['p95']:.3f}" for name, p in r["phases_ms"].items()
            )
            lines.append(f"{'':<26}phases median/p95: {parts}; {wall}")
        else:
            lines.append(f"{'':<26}{wall} with {r['workers']} workers (phases not measured)")
    return "\n".join(lines)


def _has_phases(row: dict) -> bool:
    """Whether ``row``'s phases were measured (not with several workers)."""
    return bool(np.isfinite(row["phases_ms"]["rest"]["median"]))


def markdown(rows: list[dict], info: dict) -> str:
    """The tables of ``make bench`` (docs/benchmarks.md): steps, then phases."""
    head = (
        "| scenario | solver | M | N | step median (ms) | step p95 (ms) | step p99 (ms) "
        "| solver median (ms) | solver p95 (ms) | outside solver median (ms) "
        "| step / solver | peak memory (MB) | workers | wall per simulated s |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = [
        f"| {r['scenario']} | {r['solver']} | {r['robots']} | {r['horizon']} "
        f"| {r['step_time_ms']['median']:.3f} | {r['step_time_ms']['p95']:.3f} "
        f"| {r['step_time_ms']['p99']:.3f} "
        f"| {r['solver_time_ms']['median']:.3f} | {r['solver_time_ms']['p95']:.3f} "
        f"| {r['outside_solver_ms']['median']:.3f} "
        f"| {r['overhead_ratio_median']:.2f} | {r['peak_memory_mb']:.0f} "
        f"| {r['workers']} | {r['wall_per_simulated_s']:.2f} |"
        for r in rows
    ]
    phase_head = (
        "| scenario | solver | M | N | "
        + " | ".join(f"{name} median / p95 (ms)" for name in PHASES)
        + " |\n|---|---|---|---|"
        + "---|" * len(PHASES)
        + "\n"
    )
    phase_lines = [
        f"| {r['scenario']} | {r['solver']} | {r['robots']} | {r['horizon']} | "
        + " | ".join(
            f"{r['phases_ms'][name]['median']:.3f} / {r['phases_ms'][name]['p95']:.3f}"
            for name in PHASES
        )
        + " |"
        for r in rows
        if _has_phases(r)
    ]
    where = f"{info['processor']}, {info['cpus']} cores, Python {info['python']}"
    text = f"Measured on {where}.\n\n" + head + "\n".join(lines) + "\n"
    if phase_lines:  # none with several workers
        text += "\nThe same steps by phase:\n\n" + phase_head + "\n".join(phase_lines) + "\n"
    return text


def machine() -> dict:
    """Where the numbers came from."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": cpu,
        "cpus": os.cpu_count(),
        "system": platform.system(),
    }

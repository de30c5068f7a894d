"""Control-step benchmark: closed-loop runs, all robot-steps timed.

The control-step time is the wall time of the controller's ``step`` (everything: gathering,
linearising, writing values, the solver, checks, the epilogue); the solver time is the wall
time inside the solver library's calls for that step (value update with its numeric
refactorisation, warm start and iterations). Both are measured in the same run, so their
ratio is the Python overhead factor. For the QP controller each step is also split into
its phases (``StepResult.phases``): linearise, write, solve, check and the rest; "outside"
is everything but the solver (step time minus solver time).

A closed loop is deterministic, so every run of a setting steps the same robot-steps in
the same order. Each robot-step's fastest time over the runs (its per-step minimum) is
then what it costs with the machine's noise taken out, and the median and p95 of those
minima are reported beside the pooled statistics: on a shared machine the pooled median of
identical runs can move by 40 % within minutes, their per-step minimum by a few per cent.

``bench_baseline`` times our controller and a baseline (the thesis's method with CasADi +
IPOPT, ``sims.casadi_baseline``) in the same process, alternating their runs, and gives
the ratio of their medians.
"""

import os
import platform
import resource
import time
from collections.abc import Callable

import numpy as np

from sims.metrics import summary_stats
from sims.scenario import Scenario
from sims.simulator import simulate
from sqp_formation.controller import SQPController
from sqp_formation.errors import ConfigError

PHASES = ("linearise", "write", "solve", "check", "rest")


class _Timings:
    """The step and solver times (s) of every robot-step a factory's controllers ran, and
    the wall and simulated time of the runs.

    Parameters
    ----------
    make : ``f(config, goal, robot_id) -> controller`` whose ``step`` is to be timed
    """

    def __init__(self, make: Callable = SQPController):
        self.make = make
        self.step: list[float] = []
        self.solver: list[float] = []
        self.iterations: list[int] = []
        self.phases: dict[str, list[float]] = {name: [] for name in PHASES}
        self.runs: list[int] = []  # robot-steps recorded by each run
        self.wall = self.simulated = 0.0
        self._made: list = []  # the controllers of the run going on (one worker only)
        self.qps = 0  # QPs solved in the recorded robot-steps
        # QPs the "osqp+piqp" back-ends handed to PIQP and PIQP answers used; None once a
        # run had another back-end or several workers
        self.handed: dict | None = {"to_piqp": 0, "piqp_used": 0}

    def factory(self, config, goal, robot_id):
        """A controller from ``make`` whose ``step`` records its result's times."""
        controller = self.make(config, goal, robot_id)
        self._made.append(controller)
        inner = controller.step

        def timed_step(*args, **kwargs):
            result = inner(*args, **kwargs)
            self.step.append(result.step_time)
            self.solver.append(result.solver_time)
            self.iterations.append(result.qp_iterations)
            self.qps += result.sqp_iterations
            for name in PHASES:
                self.phases[name].append(result.phases.get(name, np.nan))
            return result

        controller.step = timed_step
        return controller

    def run(self, scenario: Scenario, workers: int = 1) -> None:
        """One closed-loop run of ``scenario``, its robot-steps added."""
        before = len(self.step)
        started = time.perf_counter()
        if workers == 1:
            log = simulate(scenario, controller_factory=self.factory)
        else:
            log = simulate(scenario, workers=workers)  # times over the robot-steps that ran
            self.step.extend(log.step_time)
            self.solver.extend(log.solver_time)
            for name in PHASES:
                self.phases[name].extend(np.full(log.step_time.size, np.nan))
        self.wall += time.perf_counter() - started
        self.simulated += float(log.times[-1])
        self.runs.append(len(self.step) - before)
        self._count_handovers(workers)

    def _count_handovers(self, workers: int) -> None:
        """Add the run's hand-overs to ``handed`` and let its controllers go."""
        backends = [getattr(c, "backend", None) for c in self._made]
        self._made = []
        if self.handed is None:
            return
        if workers != 1 or not backends or not all(hasattr(b, "handovers") for b in backends):
            self.handed = None
            return
        self.handed["to_piqp"] += sum(b.handovers for b in backends)
        self.handed["piqp_used"] += sum(b.piqp_answers for b in backends)

    def per_step_minimum(self) -> dict | None:
        """Statistics of each robot-step's fastest time over the runs recorded so far.

        Returns
        -------
        ``runs`` and ``step_time_ms``, ``solver_time_ms``, ``outside_solver_ms`` (each the
        minimum of that quantity over the runs, then ``summary_stats``); None with fewer
        than two runs, or where the runs did not step the same robot-steps: different
        lengths or (one worker) solver iterations, as a solver time limit can make them.
        """
        runs = self.runs
        if len(runs) < 2 or len(set(runs)) != 1:
            return None
        shape = (len(runs), runs[0])
        if len(self.iterations) == len(self.step):  # not recorded with several workers
            iterations = np.array(self.iterations).reshape(shape)
            if not (iterations == iterations[0]).all():
                return None
        return per_step_minima(
            np.array(self.step).reshape(shape), np.array(self.solver).reshape(shape)
        )

    def handovers(self) -> dict | None:
        """``{"qps", "to_piqp", "piqp_used"}``: the QPs solved, the hand-overs of the
        ``"osqp+piqp"`` back-ends to PIQP (a QP solved again centred on the robot can be
        handed over twice) and the PIQP answers used; None for other back-ends, or with
        several workers."""
        if self.handed is None or not self.runs:
            return None
        return {"qps": self.qps, **self.handed}

    def row(self, scenario: Scenario, solver: str, workers: int = 1) -> dict:
        """The statistics over every recorded robot-step (``bench_scenario``'s layout)."""
        step_s, solver_s = np.array(self.step), np.array(self.solver)
        st, so = summary_stats(step_s), summary_stats(solver_s)
        return {
            "scenario": scenario.name,
            "solver": solver,
            "horizon": scenario.controller.mpc.horizon,
            "robots": len(scenario.robots),
            "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "samples": int(step_s.size),
            "step_time_ms": st,
            "solver_time_ms": so,
            "outside_solver_ms": summary_stats(step_s - solver_s),
            "phases_ms": {name: summary_stats(values) for name, values in self.phases.items()},
            "overhead_ratio_median": st["median"] / so["median"],
            "per_step_min": self.per_step_minimum(),
            "handovers": self.handovers(),
            "workers": workers,
            "wall_per_simulated_s": (
                self.wall / self.simulated if self.simulated > 0 else float("nan")
            ),
        }


def per_step_minima(step: np.ndarray, solver: np.ndarray) -> dict:
    """Each robot-step's fastest time over R runs of one closed loop, summarised.

    Parameters
    ----------
    step, solver : (R, S) step and solver times (s) of the S robot-steps of each run

    Returns
    -------
    ``runs`` (R) and ``step_time_ms``, ``solver_time_ms``, ``outside_solver_ms``: the
    minimum of that quantity over the runs, per robot-step, then ``summary_stats``.
    """
    return {
        "runs": int(step.shape[0]),
        "step_time_ms": summary_stats(step.min(axis=0)),
        "solver_time_ms": summary_stats(solver.min(axis=0)),
        "outside_solver_ms": summary_stats((step - solver).min(axis=0)),
    }


def bench_scenario(scenario: Scenario, repeats: int = 5, workers: int = 1) -> dict:
    """Run ``scenario`` ``repeats`` times; statistics over every robot-step of all runs.

    Parameters
    ----------
    scenario : the scenario, with its controller configuration (horizon, solver)
    repeats : closed-loop runs; their robot-steps are pooled
    workers : processes stepping the robots (``simulate(workers=...)``); with more than
        one the step and solver times come from the run logs and the phases are not
        measured (NaN, null in the JSON: the results stay in the workers)
    """
    timings = _Timings()
    for _ in range(repeats):
        timings.run(scenario, workers)
    return timings.row(scenario, scenario.controller.solver.backend, workers)


BASELINES = ("casadi", "casadi-jit")
"""``bench_baseline``'s baselines: the thesis's method with CasADi + IPOPT
(``sims.casadi_baseline``), its graph evaluated by CasADi's virtual machine or compiled to C
at setup."""


def baseline_factory(scenario: Scenario, baseline: str = "casadi") -> Callable:
    """``f(config, goal, robot_id)`` making the baseline's controllers for ``scenario``.

    Parameters
    ----------
    scenario : the scenario (its obstacle and robot counts size the CasADi graph's slots,
        as a user writing the NLP for it would)
    baseline : one of ``BASELINES``

    Raises
    ------
    ConfigError : an unknown baseline, or casadi not installed (field ``baseline``)
    """
    if baseline not in BASELINES:
        raise ConfigError("baseline", f"must be one of {BASELINES}, got {baseline!r}")
    from sims.casadi_baseline import CasadiController, RowSlots, check_casadi

    check_casadi()
    obstacles, robots = len(scenario.obstacles), len(scenario.robots)

    def factory(config, goal, robot_id):
        slots = RowSlots.fitted(config, obstacles, robots)
        return CasadiController(config, goal, robot_id, jit=baseline == "casadi-jit", slots=slots)

    return factory


def bench_baseline(
    scenario: Scenario, repeats: int = 5, baseline: str = "casadi"
) -> tuple[dict, dict]:
    """Our QP controller and a baseline on ``scenario``, in one process, alternately.

    The runs go ours, baseline, ours, baseline, ... (``repeats`` of each), so that both see
    the same machine load; the baseline's graph is built (or compiled) before the first
    timed run.

    Parameters
    ----------
    scenario : the scenario, with its controller configuration
    repeats : closed-loop runs of each controller; their robot-steps are pooled
    baseline : one of ``BASELINES``

    Returns
    -------
    (ours, theirs): ours in ``bench_scenario``'s layout; theirs too (its ``solver`` is the
    baseline's name, its phases NaN), with ``iterations`` (IPOPT's per robot-step: median,
    p95, max) and ``ratio_step_median`` / ``ratio_solver_median``, its medians over ours,
    and ``ratio_step_min_median``, the same of the per-step minima (None below two runs).
    """
    make = baseline_factory(scenario, baseline)
    first = scenario.robots[0]
    make(scenario.controller, first.goal, 0)  # build (compile) the shared graph untimed
    ours, theirs = _Timings(), _Timings(make)
    for _ in range(repeats):
        ours.run(scenario)
        theirs.run(scenario)
    mine = ours.row(scenario, scenario.controller.solver.backend)
    other = theirs.row(scenario, baseline)
    iterations = np.array(theirs.iterations, dtype=float)
    other["iterations"] = {
        "median": float(np.median(iterations)),
        "p95": float(np.percentile(iterations, 95)),
        "max": float(np.max(iterations)),
    }
    other["ratio_step_median"] = other["step_time_ms"]["median"] / mine["step_time_ms"]["median"]
    other["ratio_solver_median"] = (
        other["solver_time_ms"]["median"] / mine["solver_time_ms"]["median"]
    )
    other["ratio_step_min_median"] = minima_ratio(mine["per_step_min"], other["per_step_min"])
    return mine, other


def minima_ratio(base: dict | None, other: dict | None) -> float | None:
    """``other``'s step median over ``base``'s (two ``per_step_minima``), or None where
    either is None (one repeat, or runs that are not one closed loop)."""
    if not base or not other:
        return None
    return other["step_time_ms"]["median"] / base["step_time_ms"]["median"]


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
        if (handed := r.get("handovers")) is not None:
            wall += (
                f"; {handed['to_piqp']} of {handed['qps']} QPs handed to PIQP "
                f"({handed['piqp_used']} answers used)"
            )
        least = r["per_step_min"]
        if least is not None:
            lines.append(
                f"{'':<26}per-step minimum of {least['runs']} runs: "
                f"step median/p95 {least['step_time_ms']['median']:.3f}/"
                f"{least['step_time_ms']['p95']:.3f}, "
                f"solver {least['solver_time_ms']['median']:.3f}, "
                f"outside {least['outside_solver_ms']['median']:.3f}"
            )
        if _has_phases(r):
            parts = ", ".join(
                f"{name} {p['median']:.3f}/{p['p95']:.3f}" for name, p in r["phases_ms"].items()
            )
            lines.append(f"{'':<26}phases median/p95: {parts}; {wall}")
        else:
            lines.append(f"{'':<26}{wall} with {r['workers']} workers (phases not measured)")
    return "\n".join(lines)


def baseline_table(rows: list[dict]) -> str:
    """The baselines' lines: step and solver medians and p95, IPOPT iterations and the
    ratio of step medians over ours (same run)."""
    head = (
        f"{'baseline':<12}{'scenario':<12}{'M':>4}{'N':>4}{'step med':>10}{'step p95':>10}"
        f"{'solver med':>11}{'solver p95':>11}{'iters':>7}{'x ours':>8}{'x (min)':>9}"
        "   (ms per robot-step; iters = median; x ours = step medians, baseline / ours;"
        " (min) = of the per-step minima)"
    )
    lines = [head]
    for r in rows:
        st, so = r["step_time_ms"], r["solver_time_ms"]
        lines.append(
            f"{r['solver']:<12}{r['scenario']:<12}{r['robots']:>4}{r['horizon']:>4}"
            f"{st['median']:>10.3f}{st['p95']:>10.3f}{so['median']:>11.3f}{so['p95']:>11.3f}"
            f"{r['iterations']['median']:>7.0f}{r['ratio_step_median']:>8.1f}"
            f"{_ratio(r['ratio_step_min_median']):>9}"
        )
    return "\n".join(lines)


def baseline_markdown(rows: list[dict]) -> str:
    """The baselines' markdown table (appended to ``markdown``'s)."""
    head = (
        "| baseline | scenario | M | N | step median (ms) | step p95 (ms) "
        "| solver median (ms) | solver p95 (ms) | iterations (median / p95) "
        "| step median / ours | the same, per-step minima |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = [
        f"| {r['solver']} | {r['scenario']} | {r['robots']} | {r['horizon']} "
        f"| {r['step_time_ms']['median']:.3f} | {r['step_time_ms']['p95']:.3f} "
        f"| {r['solver_time_ms']['median']:.3f} | {r['solver_time_ms']['p95']:.3f} "
        f"| {r['iterations']['median']:.0f} / {r['iterations']['p95']:.0f} "
        f"| {r['ratio_step_median']:.1f} | {_ratio(r['ratio_step_min_median'])} |"
        for r in rows
    ]
    return (
        "\nThe baseline, timed in the same run (alternating runs):\n\n"
        + head
        + "\n".join(lines)
        + "\n"
    )


def _ratio(value: float | None) -> str:
    """A ratio with one decimal, or "n/a" for None."""
    return "n/a" if value is None else f"{value:.1f}"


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
    least_lines = [
        f"| {r['scenario']} | {r['solver']} | {r['robots']} | {r['horizon']} "
        f"| {least['runs']} | {least['step_time_ms']['median']:.3f} "
        f"| {least['step_time_ms']['p95']:.3f} | {least['solver_time_ms']['median']:.3f} "
        f"| {least['outside_solver_ms']['median']:.3f} |"
        for r in rows
        if (least := r["per_step_min"]) is not None
    ]
    where = f"{info['processor']}, {info['cpus']} cores, Python {info['python']}"
    text = f"Measured on {where}.\n\n" + head + "\n".join(lines) + "\n"
    if least_lines:
        text += (
            "\nEach robot-step's fastest time over the identical runs (per-step minimum):\n\n"
            "| scenario | solver | M | N | runs | step median (ms) | step p95 (ms) "
            "| solver median (ms) | outside solver median (ms) |\n"
            "|---|---|---|---|---|---|---|---|---|\n" + "\n".join(least_lines) + "\n"
        )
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

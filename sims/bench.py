"""Control-step benchmark: closed-loop runs, all robot-steps timed.

The control-step time is the wall time of ``SQPController.step`` (everything: shifting,
linearising, writing values, OSQP, checks); the solver time is OSQP's own run time for
that step (its update, i.e. the numeric refactorisation, plus its iterations). Both are
measured in the same run, so their ratio is the Python overhead factor.
"""

import platform

import numpy as np

from sims.metrics import summary_stats
from sims.scenario import Scenario
from sims.simulator import simulate


def bench_scenario(scenario: Scenario, repeats: int = 5) -> dict:
    """Run ``scenario`` ``repeats`` times; statistics over every robot-step of all runs."""
    step, solver = [], []
    for _ in range(repeats):
        log = simulate(scenario)
        step.append(log.step_time.ravel())
        solver.append(log.solver_time.ravel())
    step_s, solver_s = np.concatenate(step), np.concatenate(solver)
    st, so = summary_stats(step_s), summary_stats(solver_s)
    import resource

    return {
        "scenario": scenario.name,
        "solver": scenario.controller.solver.backend,
        "horizon": scenario.controller.mpc.horizon,
        "robots": len(scenario.robots),
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "samples": int(step_s.size),
        "step_time_ms": st,
        "solver_time_ms": so,
        "overhead_ratio_median": st["median"] / so["median"],
    }


def machine() -> dict:
    """Where the numbers came from."""
    import os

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

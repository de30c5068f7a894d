"""The benchmark's statistics: the per-step minimum over identical closed-loop runs."""

from dataclasses import replace

import numpy as np

from sims import bench
from sims.scenario import load_scenario


def _short(name: str = "single", steps: int = 12):
    scenario = load_scenario(name).with_horizon(10)
    return replace(scenario, duration=steps * scenario.controller.mpc.dt)


def test_per_step_minimum_is_each_robot_steps_fastest_run():
    timings = bench._Timings()
    scenario = _short()
    for _ in range(3):
        timings.run(scenario)
    least = timings.per_step_minimum()
    assert least is not None and least["runs"] == 3 and len(set(timings.runs)) == 1
    step = np.array(timings.step).reshape(3, -1)
    solver = np.array(timings.solver).reshape(3, -1)
    assert np.isclose(least["step_time_ms"]["median"], 1e3 * np.median(step.min(axis=0)))
    assert np.isclose(least["solver_time_ms"]["max"], 1e3 * solver.min(axis=0).max())
    assert np.isclose(
        least["outside_solver_ms"]["median"], 1e3 * np.median((step - solver).min(axis=0))
    )
    # each step's minimum is at most each of its runs: the minima's quantiles are at most
    # the pooled ones, and a step is never faster than its solver part
    row = timings.row(scenario, "osqp")
    assert row["per_step_min"] == least
    for key in ("step_time_ms", "solver_time_ms", "outside_solver_ms"):
        for stat in ("median", "p95", "max"):
            assert least[key][stat] <= row[key][stat] + 1e-12
    assert least["step_time_ms"]["median"] >= least["solver_time_ms"]["median"]


def test_no_per_step_minimum_from_one_run_or_runs_that_differ():
    timings = bench._Timings()
    timings.run(_short())
    assert timings.per_step_minimum() is None  # one run
    timings.run(_short(steps=8))
    assert timings.per_step_minimum() is None  # not the same robot-steps
    same_length = bench._Timings()
    same_length.step, same_length.solver = [1e-3] * 4, [5e-4] * 4
    same_length.iterations, same_length.runs = [50, 75, 50, 100], [2, 2]
    assert same_length.per_step_minimum() is None  # the same length, other iterations
    same_length.iterations = [50, 75, 50, 75]
    assert same_length.per_step_minimum()["runs"] == 2


def test_bench_counts_the_qps_handed_to_piqp():
    scenario = _short("swap4", steps=20).with_solver("osqp+piqp")
    row = bench.bench_scenario(scenario, repeats=1)
    handed = row["handovers"]
    assert handed["qps"] == row["samples"]  # one QP per robot-step (real-time iteration)
    assert 0 < handed["piqp_used"] <= handed["to_piqp"] < handed["qps"]
    line = f"{handed['to_piqp']} of {handed['qps']} QPs handed to PIQP ({handed['piqp_used']}"
    assert line in bench.table([row])
    assert bench.bench_scenario(_short(), repeats=1)["handovers"] is None  # plain OSQP


def test_bench_tables_show_the_per_step_minimum():
    row = bench.bench_scenario(_short(), repeats=2)
    assert row["per_step_min"]["runs"] == 2
    assert "per-step minimum of 2 runs" in bench.table([row])
    text = bench.markdown([row], bench.machine())
    assert "per-step minimum" in text and "| single | osqp | 1 | 10 | 2 |" in text
    alone = bench.bench_scenario(_short(), repeats=1)
    assert alone["per_step_min"] is None
    assert "per-step minimum" not in bench.table([alone])
    assert "per-step minimum" not in bench.markdown([alone], bench.machine())

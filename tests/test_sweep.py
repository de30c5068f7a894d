"""Sweep harness: grid files, parallel runs, resume after a kill, failures, Dask."""

import csv
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sims import sweep as sweep_mod
from sims.cli import main
from sims.sweep import COLUMNS, ResultsFile, run_sweep
from sims.sweep_spec import Trial, load_sweep, parse_method, parse_sweep
from sqp_formation.errors import ConfigError
from tests import processes

SMALL = {
    "name": "small",
    "grid": [
        {
            "scenarios": ["swap2"],
            "methods": ["exp2", "bvc"],
            "horizons": [10],
            "noise": [0, 1],
            "seeds": 2,
        }
    ],
}


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_grid_expands_and_bvc_has_no_horizon():
    sweep = parse_sweep(SMALL)
    ids = [t.trial_id for t in sweep.trials()]
    assert len(ids) == len(set(ids)) == 2 * 2 + 2 * 2  # exp2: 2 noise x 2 seeds; bvc too
    assert "swap2|bvc|N0|noise1|seed1" in ids
    assert "swap2|exp2|N10|noise0|seed0" in ids


def test_grids_share_trials_once():
    data = {"grid": [SMALL["grid"][0], {**SMALL["grid"][0], "seeds": 3}]}
    assert len(parse_sweep(data).trials()) == 2 * 2 * 3


def test_builtin_sweeps_cover_the_acceptance_grid():
    full = load_sweep("full")
    trials = full.trials()
    for scenario in ("swap2", "narrow_passage", "pentagon", "swap4"):
        mine = [t for t in trials if t.scenario == scenario and t.method == "exp2"]
        assert {t.horizon for t in mine} == {20, 40, 60, 70}
        assert {t.noise for t in mine} == {0, 1, 2}
        assert len({t.seed for t in mine}) >= 50
    assert any(t.method == "bvc" and t.scenario == "swap4" for t in trials)
    assert len(load_sweep("quick").trials()) < len(trials)


def test_methods_map_to_sharing_policies():
    assert parse_method("exp3").rate == 3 and parse_method("exp3").sharing == "exponential"
    assert parse_method("uniform3").stride == 3
    assert parse_method("bvc").controller == "bvc"
    for bad in ("exp1", "uniform0", "fancy", "exp"):
        with pytest.raises(ConfigError, match="method"):
            parse_method(bad)


@pytest.mark.parametrize(
    ("grid", "field"),
    [
        ({"methods": ["full", "telepathy"]}, "grid[0].methods"),
        ({"scenarios": ["swap2", "moon"]}, "grid[0].scenarios"),
        ({"colour": "red"}, "grid[0].colour"),
        ({"noise": [0, 3]}, "grid[0].noise"),
        ({"seeds": 0}, "grid[0].seeds"),
        ({"horizons": [0]}, "grid[0].horizons"),
        ({"horizons": "20"}, "grid[0].horizons"),
    ],
)
def test_bad_sweep_file_is_one_line_exit_2_before_any_trial(tmp_path, capsys, grid, field):
    table = {**SMALL["grid"][0], **grid}
    lines = [f"{k} = {_toml(v)}" for k, v in table.items()]
    path = tmp_path / "bad.toml"
    path.write_text("[[grid]]\n" + "\n".join(lines) + "\n")
    results = tmp_path / "r.csv"
    assert main(["sweep", str(path), "--results", str(results)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err
    assert not results.exists()  # nothing ran, nothing written


def _toml(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return f'"{v}"' if isinstance(v, str) else str(v)


def test_unknown_top_level_key_and_missing_file(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text('nmae = "x"\n')
    assert main(["sweep", str(path)]) == 2
    assert "nmae" in capsys.readouterr().err
    assert main(["sweep", str(tmp_path / "none.toml")]) == 2
    assert "sweep" in capsys.readouterr().err


def test_parallel_sweep_writes_one_row_per_trial_then_skips_them(tmp_path):
    results = tmp_path / "r.csv"
    out = run_sweep(parse_sweep(SMALL), results, workers=2, progress=False)
    rows = _rows(results)
    assert (out.total, out.ran, out.failed) == (8, 8, 0)
    assert sorted(r["trial_id"] for r in rows) == sorted(
        t.trial_id for t in parse_sweep(SMALL).trials()
    )
    assert all(r["status"] == "ok" and r["reached"] == "True" for r in rows)
    assert {r["worker"] for r in rows} != {""}
    noisy = {
        r["seed"]: float(r["mean_path_length_m"])
        for r in rows
        if r["trial_id"].startswith("swap2|exp2|N10|noise1")
    }
    assert noisy["0"] != noisy["1"]  # the seed reaches the noise
    again = run_sweep(parse_sweep(SMALL), results, workers=2, progress=False)
    assert (again.skipped, again.ran) == (8, 0)
    assert len(_rows(results)) == 8


def test_failed_trial_is_recorded_and_retried_only_on_request(tmp_path, monkeypatch):
    real = sweep_mod._simulate

    def flaky(trial: Trial) -> dict:
        if trial.seed == 1 and trial.method == "exp2":
            raise RuntimeError("solver exploded")
        return real(trial)

    monkeypatch.setattr(sweep_mod, "_simulate", flaky)
    results = tmp_path / "r.csv"
    out = run_sweep(parse_sweep(SMALL), results, workers=1, progress=False)
    assert (out.ran, out.failed) == (8, 2)
    errors = [r for r in _rows(results) if r["status"] == "error"]
    assert len(errors) == 2 and all("RuntimeError: solver exploded" in r["error"] for r in errors)
    assert run_sweep(parse_sweep(SMALL), results, workers=1, progress=False).ran == 0
    monkeypatch.setattr(sweep_mod, "_simulate", real)
    retry = run_sweep(parse_sweep(SMALL), results, workers=1, retry_failed=True, progress=False)
    assert (retry.ran, retry.failed) == (2, 0)
    assert len(_rows(results)) == 10  # the failures stay on record; the last row counts


def test_torn_last_row_is_dropped_and_rerun(tmp_path):
    results = tmp_path / "r.csv"
    run_sweep(parse_sweep(SMALL), results, workers=1, progress=False)
    text = results.read_text().splitlines(keepends=True)
    results.write_text("".join(text[:-1]) + text[-1][:25])  # killed mid-write
    out = run_sweep(parse_sweep(SMALL), results, workers=1, progress=False)
    assert out.ran == 1
    rows = _rows(results)
    assert len(rows) == 8 and len({r["trial_id"] for r in rows}) == 8


@pytest.mark.parametrize(
    "content",
    [
        b"a,b\n1,2\n",
        b"my notes\nline two without a newline",  # not ours: its last line must survive
        b"one line without a newline",
        b"\xff\xfe not UTF-8\nat all",
        ",".join(COLUMNS).encode(),  # our header, torn before its newline
    ],
)
def test_results_file_with_other_columns_is_refused_and_left_as_it_was(tmp_path, content):
    path = tmp_path / "r.csv"
    path.write_bytes(content)
    why = "is not UTF-8 text" if content.startswith(b"\xff") else "has other columns"
    with pytest.raises(ConfigError, match=f"^results: {path} {why}"):
        ResultsFile(path)
    assert path.read_bytes() == content


def _one_cell(scenario: str, seeds: int = 1) -> dict:
    """A sweep table of one grid cell: ``scenario`` by position sharing at N = 5."""
    grid = {"scenarios": [scenario], "methods": ["position"], "horizons": [5], "noise": [0]}
    return {"name": "s", "grid": [{**grid, "seeds": seeds}]}


def test_a_grid_of_more_than_10000_seeds_per_cell_is_refused():
    with pytest.raises(ConfigError, match=r"seeds: at most 10000"):
        parse_sweep(_one_cell("swap2", seeds=100_000_000_000))


def test_a_row_torn_inside_a_utf8_character_is_dropped_and_the_file_kept(tmp_path):
    path = tmp_path / "r.csv"
    header = (",".join(COLUMNS) + "\n").encode()
    path.write_bytes(header + "error: é".encode()[:-1])  # killed between the é's two bytes
    ResultsFile(path)
    assert path.read_bytes() == header


def test_a_bad_scenario_file_in_the_grid_is_refused_before_any_trial(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "[[robots]]\nstart = [0.0, 0.0, 0.0]\ngoal = [1.0, 0.0, 0.0]\n[[obstacles]]\n"
        "position = [3.0, 0.0]\nradius = -0.3\n"
    )
    with pytest.raises(ConfigError, match=r"scenarios.*obstacles\[0\]\.radius"):
        parse_sweep(_one_cell(str(bad)))


def test_killed_sweep_resumes_without_redoing_trials(tmp_path):
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(
        '[[grid]]\nscenarios = ["swap2"]\nmethods = ["exp2"]\nhorizons = [10]\n'
        "noise = [1]\nseeds = 24\n"
    )
    results = tmp_path / "r.csv"
    cmd = [sys.executable, "-m", "sims.cli", "sweep", str(sweep_file), "--results", str(results)]
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    with processes.started([*cmd, "--workers", "2"], **quiet):
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (not results.exists() or len(_rows(results)) < 4):
            time.sleep(0.05)
    before = _rows(results)
    assert 4 <= len(before) < 24, "the sweep should have been killed part-way"
    done = processes.run([*cmd, "--workers", "2"], timeout=600, check=True)
    after = _rows(results)
    assert f"{len(before)} already done, {24 - len(before)} run now" in done.stdout
    assert after[: len(before)] == before  # what was written stays as it was
    assert sorted(r["trial_id"] for r in after) == sorted(
        f"swap2|exp2|N10|noise1|seed{s}" for s in range(24)
    )


def test_progress_reports_eta(tmp_path, capsys):
    run_sweep(parse_sweep(SMALL), tmp_path / "r.csv", workers=1, progress=True)
    err = capsys.readouterr().err
    assert "8 trials to run" in err and "ETA" in err and "8/8 100%" in err


def test_cli_grid_flags_and_summary(tmp_path, capsys):
    results = tmp_path / "r.csv"
    argv = ["sweep", "--scenarios", "swap2", "--methods", "full", "--horizons", "10"]
    assert main([*argv, "--seeds", "1", "--results", str(results), "--no-progress"]) == 0
    assert "1 trials, 0 already done, 1 run now (0 failed)" in capsys.readouterr().out
    assert main([*argv, "--workers", "0", "--results", str(results)]) == 2
    assert "workers" in capsys.readouterr().err
    assert main(["sweep", "quick", "--seeds", "3"]) == 2  # a file or flags, not both
    assert "not both" in capsys.readouterr().err


def test_stalled_run_ends_early_and_reached_run_does_not_stall():
    from sims.noise import ProcessNoise
    from sims.scenario import load_scenario
    from sims.simulator import simulate

    # stuck without the safety layer (with it, this run reaches at step 84)
    stuck = load_scenario("narrow_passage").with_settings(["avoidance.safety_layer=false"])
    stuck = stuck.with_overrides(horizon=10, sharing="position")
    log = simulate(stuck, noise=ProcessNoise(0, 0), stall_timeout_s=5.0)
    assert log.reached_step is None and log.stalled_step is not None
    assert log.times[-1] < load_scenario("narrow_passage").duration
    ok = simulate(load_scenario("swap2"), stall_timeout_s=5.0)
    assert ok.reached_step is not None and ok.stalled_step is None


def test_dask_local_cluster_gives_the_same_rows_as_local_processes(tmp_path):
    distributed = pytest.importorskip("distributed")
    local = tmp_path / "local.csv"
    run_sweep(parse_sweep(SMALL), local, workers=2, progress=False)
    with distributed.LocalCluster(
        host="127.0.0.1", n_workers=2, threads_per_worker=1, dashboard_address=None
    ) as cluster:
        remote = tmp_path / "dask.csv"
        out = run_sweep(parse_sweep(SMALL), remote, scheduler=cluster.scheduler_address)
    assert (out.ran, out.failed) == (8, 0)
    key = ("reached", "mean_path_length_m", "travel_time_s", "energy", "collisions")
    mine = {r["trial_id"]: tuple(r[k] for k in key) for r in _rows(local)}
    theirs = {r["trial_id"]: tuple(r[k] for k in key) for r in _rows(remote)}
    assert mine == theirs
    assert _rows(remote)[0].keys() == set(COLUMNS)


def test_unreachable_scheduler_is_a_one_line_error(tmp_path, capsys):
    argv = ["sweep", "--scenarios", "swap2", "--methods", "full", "--horizons", "10"]
    argv += ["--results", str(tmp_path / "r.csv")]
    assert main([*argv, "--scheduler", "tcp://127.0.0.1:9"]) == 2
    assert "scheduler" in capsys.readouterr().err


RUNNER_ERRORS = [
    ((0, None), "workers: must be >= 1, got 0"),
    ((2, "tcp://127.0.0.1:1"), "workers: --workers and --scheduler contradict each other"),
    (
        (None, "127.0.0.1:1"),
        "scheduler: expected an address like tcp://HOST:PORT, got '127.0.0.1:1'",
    ),
]


@pytest.mark.parametrize("prefix", ["", "--"])
def test_check_runner_refuses_bad_workers_and_scheduler_naming_the_option(prefix):
    from sims.sweep import check_runner

    for workers, scheduler in [(None, None), (2, None), (None, "tcp://127.0.0.1:8786")]:
        check_runner(workers, scheduler, prefix=prefix)
    for (workers, scheduler), message in RUNNER_ERRORS:
        with pytest.raises(ConfigError) as err:
            check_runner(workers, scheduler, prefix=prefix)
        assert str(err.value) == prefix + message


@pytest.mark.parametrize(
    "argv, prefix",
    [
        (["sweep", "--scenarios", "swap2", "--methods", "full", "--horizons", "10"], ""),
        (["tune", "swap2", "--vary", "solver.eps_rel=1e-3"], "--"),
    ],
    ids=["sweep", "tune"],
)
def test_sweep_and_tune_check_workers_and_scheduler_by_the_one_check(
    argv, prefix, tmp_path, capsys, monkeypatch
):
    """One check for both commands (they had a copy each), in their own option style."""
    seen = []

    def check(workers, scheduler, prefix=""):
        seen.append((workers, scheduler, prefix))
        raise ConfigError("checked", "by sims.sweep.check_runner")

    monkeypatch.setattr(sweep_mod, "check_runner", check)
    assert main([*argv, "--workers", "3", "--results", str(tmp_path / "r.csv")]) == 2
    assert seen == [(3, None, prefix)]
    assert capsys.readouterr().err == "sqp-formation: error: checked: by sims.sweep.check_runner\n"
    assert list(tmp_path.iterdir()) == []  # before anything is written


# -- the settings axis (issue 19) ------------------------------------------------------------
SET_GRID = {
    "scenarios": ["swap2"],
    "methods": ["exp2"],
    "horizons": [10],
    "noise": [0],
    "seeds": 1,
    "set": {"relaxation.robot.l1_weight": [200, 20000], "relaxation.robot.mode": ["hard", "soft"]},
}


def test_set_axis_is_a_cartesian_product_recorded_in_each_row(tmp_path):
    sweep = parse_sweep({"grid": [SET_GRID]})
    trials = sweep.trials()
    assert len(trials) == 4 and len({t.trial_id for t in trials}) == 4
    settings = {t.settings for t in trials}
    assert (("relaxation.robot.l1_weight", "200"), ("relaxation.robot.mode", "hard")) in settings
    results = tmp_path / "r.csv"
    out = run_sweep(sweep, results, workers=2, progress=False)
    assert (out.ran, out.failed) == (4, 0)
    rows = {r["settings"]: r for r in _rows(results)}
    assert set(rows) == {t.settings_text for t in trials}
    hard = rows["relaxation.robot.l1_weight=200;relaxation.robot.mode=hard"]
    soft = rows["relaxation.robot.l1_weight=200;relaxation.robot.mode=soft"]
    assert hard["robot_slack_steps"] == "" and soft["robot_slack_steps"] != ""  # hard: none
    assert float(soft["robot_multiplier_max"]) <= 200 * 1.5  # a soft row's y is its price
    assert run_sweep(sweep, results, workers=2, progress=False).ran == 0  # resumed: nothing
    # the same values as --set gives one run
    from sims.metrics import run_metrics
    from sims.scenario import load_scenario
    from sims.simulator import simulate

    scenario = load_scenario("swap2").with_settings(
        ["relaxation.robot.l1_weight=200", "relaxation.robot.mode=soft"]
    )
    m = run_metrics(simulate(scenario.with_horizon(10)), scenario.controller.mpc.input_weight)
    assert float(soft["mean_path_length_m"]) == pytest.approx(m["mean_path_length_m"], rel=1e-5)


def test_a_sweep_without_set_keeps_its_trial_ids():
    assert parse_sweep(SMALL).trials()[0].trial_id == "swap2|exp2|N10|noise0|seed0"


@pytest.mark.parametrize(
    ("setting", "field"),
    [
        ('{ "nosuch.key" = [1] }', "grid[0].set.nosuch.key"),
        ('{ "relaxation.robot.l1_weight" = [200, -1] }', "grid[0].set.relaxation.robot.l1_weight"),
        ('{ "relaxation.robot.mode" = ["maybe"] }', "grid[0].set.relaxation.robot.mode"),
        ('{ "relaxation.robot.mode" = [] }', "grid[0].set.relaxation.robot.mode"),
        ('{ "horizon" = [10] }', "grid[0].set.horizon"),
        ('"relaxation.robot.mode"', "grid[0].set"),
    ],
)
def test_bad_setting_is_one_line_exit_2_before_any_trial(tmp_path, capsys, setting, field):
    path = tmp_path / "bad.toml"
    path.write_text(
        '[[grid]]\nscenarios = ["swap2"]\nmethods = ["exp2"]\nhorizons = [10]\nnoise = [0]\n'
        f"seeds = 1\nset = {setting}\n"
    )
    results = tmp_path / "r.csv"
    assert main(["sweep", str(path), "--results", str(results)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err
    assert not results.exists()


def test_dask_runs_a_set_axis_as_local_processes_do(tmp_path):
    distributed = pytest.importorskip("distributed")
    sweep = parse_sweep({"grid": [{**SET_GRID, "set": {"relaxation.robot.l1_weight": [200]}}]})
    local = tmp_path / "local.csv"
    run_sweep(sweep, local, workers=1, progress=False)
    with distributed.LocalCluster(
        host="127.0.0.1", n_workers=1, threads_per_worker=1, dashboard_address=None
    ) as cluster:
        remote = tmp_path / "dask.csv"
        out = run_sweep(sweep, remote, scheduler=cluster.scheduler_address, progress=False)
    assert (out.ran, out.failed) == (1, 0)
    key = ("settings", "mean_path_length_m", "robot_violation_max_mm", "robot_slack_sum_m")
    assert [tuple(r[k] for k in key) for r in _rows(local)] == [
        tuple(r[k] for k in key) for r in _rows(remote)
    ]


def test_circle_with_m_robots_is_a_scenario_name():
    grid = {k: v for k, v in SET_GRID.items() if k != "set"}
    sweep = parse_sweep({"grid": [{**grid, "scenarios": ["circle3"]}]})
    assert sweep.trials()[0].scenario == "circle3"
    assert sweep_mod.load_trial_scenario("circle3").robots.__len__() == 3


def test_random_with_m_robots_draws_one_instance_per_seed():
    from sims.sweep import run_trial

    grid = {k: v for k, v in SET_GRID.items() if k != "set"}
    sweep = parse_sweep({"grid": [{**grid, "scenarios": ["random3"], "seeds": 2}]})
    trials = sweep.trials()
    assert {t.scenario for t in trials} == {"random3"} and {t.seed for t in trials} == {0, 1}
    starts = [
        np.array([r.start for r in sweep_mod.load_trial_scenario("random3", seed).robots])
        for seed in (0, 1)
    ]
    assert starts[0].shape == (3, 3) and not np.allclose(starts[0], starts[1])
    again = sweep_mod.load_trial_scenario("random3", 1).robots
    assert np.array_equal(starts[1], [r.start for r in again])  # deterministic in the seed
    row = run_trial(trials[0])
    assert row["status"] == "ok" and row["robots"] == 3
    with pytest.raises(ConfigError, match="randomM for random transitions"):
        parse_sweep({"grid": [{**grid, "scenarios": ["randomly"]}]})
    for name in ("random0", "circle0"):  # refused before any trial runs
        with pytest.raises(ConfigError, match=rf"grid\[0\]\.scenarios: {name}: robots"):
            parse_sweep({"grid": [{**grid, "scenarios": [name]}]})


def test_loss_and_delay_axes_run_asynchronous_trials_with_their_own_ids():
    from sims.sweep import run_trial
    from sims.sweep_spec import parse_sweep

    sweep = parse_sweep(
        {
            "grid": [
                {
                    "scenarios": ["swap2"],
                    "methods": ["exp2"],
                    "horizons": [20],
                    "noise": [0],
                    "seeds": 1,
                    "loss": [0.0, 0.3],
                    "delay": [0, 100],
                }
            ]
        }
    )
    trials = sweep.trials()
    assert len(trials) == 4
    assert sum(not t.asynchronous for t in trials) == 1
    ids = {t.trial_id for t in trials}
    assert "swap2|exp2|N20|noise0|seed0" in ids  # the fault-free id as without the axes
    assert "swap2|exp2|N20|noise0|seed0|loss0.3|delay100ms" in ids
    faulty = next(t for t in trials if t.loss == 0.3 and t.delay == 100)
    row = run_trial(faulty)
    assert row["status"] == "ok", row.get("error")
    assert row["loss"] == 0.3 and row["delay"] == 100
    assert row["reached"] and row["collisions"] == 0


@pytest.mark.parametrize(
    ("axis", "values"), [("loss", [1.0]), ("loss", [-0.1]), ("delay", [-5]), ("delay", [])]
)
def test_bad_fault_axis_is_an_error_naming_the_field(axis, values):
    from sims.sweep_spec import parse_sweep

    grid = {"scenarios": ["swap2"], "methods": ["exp2"], "horizons": [20], "noise": [0]}
    with pytest.raises(ConfigError, match=rf"grid\[0\]\.{axis}"):
        parse_sweep({"grid": [{**grid, "seeds": 1, axis: values}]})

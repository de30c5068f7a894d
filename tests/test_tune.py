"""``sqp-formation tune``: input checks, the report (table, Pareto front, rule, plot),
resuming after a kill."""

import csv
import json
import subprocess
import sys
import time

import pytest

from sims.cli import main
from sims.tune import (
    SettingSummary,
    pareto_front,
    parse_vary,
    recommend,
    summarise_setting,
    tune_sweep,
)
from sqp_formation.errors import ConfigError
from tests import processes


def _rows(path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize(
    ("vary", "key"),
    [
        ("nosuch.key=1", "nosuch.key"),
        ("relaxation.robot.l1_weight=-1", "relaxation.robot.l1_weight"),
        ("relaxation.robot.l1_weight=200,-1", "relaxation.robot.l1_weight"),
        ("relaxation.robot.mode=maybe", "relaxation.robot.mode"),
        ("relaxation.robot.mode=", "relaxation.robot.mode"),
        ("relaxation.robot.mode=hard,", "relaxation.robot.mode"),
        ("horizon=10,20", "horizon"),
        ("relaxation.robot", "--vary"),
    ],
)
def test_bad_vary_is_one_line_naming_the_key_exit_2_no_results(tmp_path, capsys, vary, key):
    results = tmp_path / "r.csv"
    code = main(["tune", "swap2", "--vary", vary, "--seeds", "1", "--results", str(results)])
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert key in err and "Traceback" not in err
    assert not results.exists()
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["moon", "--vary", "relaxation.robot.l1_weight=1"], "scenario"),
        (["swap2"], "--vary"),
        (["swap2", "--vary", "relaxation.robot.l1_weight=1", "--seeds", "0"], "--seeds"),
        (["swap2", "--vary", "relaxation.robot.l1_weight=1", "--noise", "0,7"], "--noise"),
        (["swap2", "--vary", "relaxation.robot.l1_weight=1", "--tolerance", "-1"], "--tolerance"),
        (["swap2", "--sweep", "relaxation"], "--sweep"),
        (["--vary", "relaxation.robot.l1_weight=1"], "scenario"),
    ],
)
def test_other_bad_input_is_one_line_exit_2(tmp_path, capsys, argv, field):
    results = tmp_path / "r.csv"
    assert main(["tune", *argv, "--results", str(results)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err
    assert not results.exists()


def test_vary_values_are_read_as_set_reads_them():
    vary = parse_vary(["relaxation.robot.l1_weight=200,2e3", "relaxation.robot.mode=hard,soft"])
    assert vary == {
        "relaxation.robot.l1_weight": [200, 2000.0],
        "relaxation.robot.mode": ["hard", "soft"],
    }
    with pytest.raises(ConfigError, match="--vary x"):
        parse_vary(["x= , "])


def test_each_scenario_keeps_its_own_horizon_and_sharing():
    sweep = tune_sweep(["swap2", "narrow_passage"], {"relaxation.robot.l1_weight": [1, 2]}, 2)
    trials = sweep.trials()
    assert len(trials) == 2 * 2 * 2
    assert {(t.method, t.horizon) for t in trials} == {("exp2", 20)}
    assert all(t.settings[0][0] == "relaxation.robot.l1_weight" for t in trials)


def _summary(name, worst, time_s, reached, runs=4, collisions=0, fallbacks=0):
    return SettingSummary(
        name,
        {
            "runs": runs,
            "reached": reached,
            "success": reached / runs,
            "worst_mm": worst,
            "travel_time_s": time_s,
            "collisions": collisions,
            "fallbacks": fallbacks,
            "errors": 0,
        },
    )


def test_pareto_front_and_the_rule():
    a = _summary("a", 0.0, 10.0, 4)  # safe, slow
    b = _summary("b", 5.0, 8.0, 4)  # faster, violates a little
    c = _summary("c", 50.0, 7.0, 4)  # fastest, violates a lot
    d = _summary("d", 5.0, 9.0, 4)  # dominated by b
    e = _summary("e", 0.0, 6.0, 3, fallbacks=2)  # fastest and safe but fails a run
    settings = [a, b, c, d, e]
    pareto_front(settings)
    assert [s.on_front for s in settings] == [True, True, True, False, True]
    assert recommend(settings, tolerance_mm=10.0) is b  # e misses a run, c violates
    assert recommend(settings, tolerance_mm=1.0) is a
    assert recommend([c, e], tolerance_mm=1.0) is None


def test_summary_of_rows():
    rows = [
        {
            "status": "ok",
            "reached": True,
            "collisions": 0,
            "safety_intrusions": 2,
            "fallbacks": 1,
            "infeasible_qps": 3,
            "deadlock": False,
            "worst_violation_mm": 4.0,
            "travel_time_s": 10.0,
            "mean_path_length_m": 5.0,
            "step_time_median_ms": 2.0,
            "step_time_p95_ms": 6.0,
            "robot_violation_max_mm": 4.0,
            "robot_violation_p95_mm": 1.0,
            "robot_multiplier_max": 900.0,
            "robot_multiplier_p99": 800.0,
        },
        {"status": "error", "reached": None},
    ]
    v = summarise_setting(rows)
    assert (v["runs"], v["errors"], v["reached"], v["success"]) == (2, 1, 1, 0.5)
    assert (v["intrusions"], v["fallbacks"], v["infeasible_qps"]) == (2, 1, 3)
    assert v["robot_max_mm"] == 4.0 and v["robot_y_max"] == 900.0
    assert v["obstacle_max_mm"] is None


def test_tune_writes_table_front_plot_and_recommendation(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    results, out = tmp_path / "t.csv", tmp_path / "report"
    # with the safety layer off: it keeps the flown distance whatever the rows' price
    argv = ["tune", "swap2", "--vary", "relaxation.robot.l1_weight=1,20000"]
    argv += ["--vary", "avoidance.safety_layer=false"]
    argv += ["--seeds", "1", "--noise", "0", "--results", str(results), "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "2 trials (0 already done, 2 run now, 0 failed)" in printed
    assert "recommendation rule: the fastest setting" in printed
    assert "robot.l1_weight=1" in printed and "robot.l1_weight=20000" in printed
    assert (out / "pareto.png").stat().st_size > 1000
    md = (out / "tune.md").read_text()
    assert "Pareto front" in md and "## swap2" in md and "robot y max/p99" in md
    data = json.loads((out / "tune.json").read_text())
    weights = {s["settings"]: s for s in data["overall"]}
    off = "avoidance.safety_layer=false;"
    cheap = weights[off + "relaxation.robot.l1_weight=1"]
    dear = weights[off + "relaxation.robot.l1_weight=20000"]
    assert cheap["robot_max_mm"] > dear["robot_max_mm"]  # a cheap slack is spent
    assert data["recommended"] == off + "relaxation.robot.l1_weight=20000"
    assert main([*argv, "--no-progress"]) == 0  # again: nothing to run
    assert "2 already done, 0 run now" in capsys.readouterr().out


def test_killed_tune_resumes_without_redoing_trials(tmp_path):
    results = tmp_path / "t.csv"
    cmd = [sys.executable, "-m", "sims.cli", "tune", "swap2", "--no-plot", "--no-progress"]
    cmd += ["--vary", "relaxation.robot.l1_weight=200,2000,20000", "--seeds", "6"]
    cmd += ["--noise", "1", "--results", str(results), "--workers", "2"]
    with processes.started(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL):
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (not results.exists() or len(_rows(results)) < 3):
            time.sleep(0.05)
    before = _rows(results)
    assert 3 <= len(before) < 18, "the tune should have been killed part-way"
    done = processes.run(cmd, timeout=600, check=True)
    after = _rows(results)
    assert f"{len(before)} already done, {18 - len(before)} run now" in done.stdout
    assert after[: len(before)] == before
    assert len({r["trial_id"] for r in after}) == len(after) == 18
    assert "recommended:" in done.stdout

"""The command line, run as a user would: a subprocess of the installed console script."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests import processes

EXE = shutil.which("sqp-formation") or str(Path(sys.executable).with_name("sqp-formation"))


def cli(*args, cwd=None):
    return processes.run([EXE, *args], cwd=cwd, timeout=300)


def error_line(out) -> str:
    """The one line of a refused command (exit 2, stderr one line), for the caller to check."""
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    return lines[0]


def write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


GOOD = """
[[robots]]
start = [0.0, 0.0, 0.0]
goal = [1.0, 0.0, 0.0]
"""
TWO = """
[[robots]]
start = [0.0, 0.0, 0.0]
[[robots]]
start = [0.0, 2.0, 0.0]
[formation]
shape = "line"
goal = [5.0, 1.0]
"""
REMOVE = """
[[events]]
time = {1}
kind = "remove"
robot = {0}
"""


@pytest.mark.parametrize(
    ("text", "extra", "field"),
    [
        ("[[robots]]\nstart = [0.0, 0.0, 0.0]\n", [], "robots[0].goal"),
        (
            GOOD + "[[obstacles]]\nposition = [3.0, 0.0]\nradius = 'wide'\n",
            [],
            "obstacles[0].radius",
        ),
        (
            GOOD + "[[obstacles]]\nposition = [nan, 0.0]\nradius = 0.3\n",
            [],
            "obstacles[0].position[0]",
        ),
        (GOOD + "[[obstacles]]\nposition = [3.0, 0.0]\nradius = -0.3\n", [], "obstacles[0].radius"),
        (GOOD + "[[obstacles]]\nposition = [1.0, 0.1]\nradius = 0.3\n", [], "robots[0].goal"),
        (GOOD, ["--horizon", "0"], "controller.horizon"),
        (GOOD + "[controller]\nhorizon = 0\n", [], "controller.horizon"),
        (GOOD, ["--set", "solver.nosuch=1"], "--set solver.nosuch: unknown key"),
        (GOOD, ["--set", "solver.eps_rel=-1"], "--set solver.eps_rel"),
        (GOOD, ["--set", "relaxation.robot.mode=squishy"], "--set relaxation.robot.mode"),
        (GOOD, ["--set", "formation=1"], "--set formation: is a section"),
        (GOOD, ["--set", "eps_rel"], "--set: expected KEY=VALUE"),
        ("obstacles = 5\n" + GOOD, [], "obstacles: expected [[obstacles]] tables"),
        (GOOD + "[obstacles]\nposition = [3.0, 0.0]\nradius = 0.3\n", [], "obstacles: expected"),
        (GOOD + "[[obstacles]]\nradius = 0.3\n", [], "obstacles[0].position: missing"),
        ("duration = 1e12\n" + GOOD, [], "duration"),
        (GOOD, ["--set", "dt=1e-300"], "duration"),
        (GOOD, ["--set", "dt=1e300"], "--set dt"),
        (GOOD, ["--set", "solver.max_iter=99999999999999999999"], "--set solver.max_iter"),
        (TWO + REMOVE.format(0, 1.0) + REMOVE.format(0, 2.0), [], "events[1].robot: robot 0"),
        (TWO + REMOVE.format(0, 1.0) + REMOVE.format(1, 2.0), [], "events[1].robot: would remove"),
    ],
)
def test_bad_input_is_one_line_exit_2_naming_the_field(tmp_path, text, extra, field):
    out = cli("run", write(tmp_path, text), *extra)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert field in lines[0]
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize("args", [["run", "no_such_scenario"], ["bench", "no_such_scenario"]])
def test_unknown_scenario_name(args):
    out = cli(*args)
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1
    assert "unknown scenario" in out.stderr and "obstacle" in out.stderr


def test_bad_option_is_one_line_exit_2():
    out = cli("run", "obstacle", "--horizon", "ten")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["run", "single", "--horizon", "5", "--json", "{tmp}/missing/m.json"], "json"),
        (["run", "single", "--horizon", "5", "--plot", "{tmp}/a.txt"], "plot"),
        (["compare", "single", "--horizon", "5", "--plot", "{tmp}/c.xyz"], "plot"),
        (["agent", "--id", "0", "swap2", "--stats", "/proc/x.json"], "stats"),
        (["world", "swap2", "--trace", "{tmp}/missing/w.npz"], "trace"),
        (["fly", "swap2", "--crazyflies", "{tmp}/cf.yaml", "--json", "{tmp}/no/f.json"], "json"),
    ],
)
def test_an_output_file_that_cannot_be_written_is_refused_before_the_run(tmp_path, args, option):
    """A flight or a world with its agents must not end by losing its results to a typo in a
    path (the agent used to hang on an unwritable --stats; world and fly wrote last). An
    empty name or one ending in ``/``: tests/test_cli_paths.py."""
    out = cli(*[a.replace("{tmp}", str(tmp_path)) for a in args], cwd=tmp_path)
    line = error_line(out)
    assert line.startswith(f"sqp-formation: error: {option}:"), out.stderr
    assert list(tmp_path.iterdir()) == []  # nothing left behind, not even an empty file


def test_a_writable_output_file_is_not_created_by_the_check(tmp_path):
    out = cli("run", "single", "--horizon", "5", "--json", str(tmp_path / "m.json"))
    assert out.returncode == 0, out.stderr
    assert json.loads((tmp_path / "m.json").read_text())["reached"] in (True, False)


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["run", "{bad}"], "scenario"),
        (["sweep", "{bad}", "--results", "{tmp}/r.csv"], "sweep"),
        (["report", "{bad}"], "results_csv"),
        (["fly", "swap2", "--crazyflies", "{bad}"], "crazyflies"),
    ],
)
def test_an_input_file_that_is_not_utf8_is_one_line_exit_2(tmp_path, args, field):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes("name = 'Müller'\n".encode("latin-1"))
    out = cli(*[a.replace("{bad}", str(bad)).replace("{tmp}", str(tmp_path)) for a in args])
    line = error_line(out)
    assert f"{field}: " in line and "not UTF-8" in line, out.stderr


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["world", "swap2", "--swarm", "a/*/b"], "--swarm"),
        (["world", "swap2", "--swarm", ""], "--swarm"),
        (["agent", "swap2", "--id", "0", "--swarm", "x*"], "--swarm"),
        (["agent", "swap2", "--id", "0", "--incarnation", "-1"], "--incarnation"),
        (["world", "swap2", "--start-timeout", "nan"], "--start-timeout"),
        (["virtual-crazyflie", "--count", "1", "--duration", "inf"], "--duration"),
        (["virtual-crazyflie", "--count", "1", "--seed", "-1"], "--seed"),
        (
            ["fly", "swap2", "--crazyflies", "cf.yaml", "--connect-timeout", "inf"],
            "--connect-timeout",
        ),
    ],
)
def test_bad_runtime_options_are_one_line_exit_2(args, option):
    """These raised from inside Zenoh or the clock (a traceback), or ran on a NaN wait."""
    out = cli(*args)
    line = error_line(out)
    assert f"argument {option}:" in line, out.stderr


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--tau", "inf"], "tau"),
        (["--battery", "0@-3"], "battery"),
        (["--battery", "0@nan"], "battery"),
        (["--sag", "0@inf"], "sag"),
        (["--offset", "0@nan,1"], "offset"),
        (["--drop-link", "0@-1"], "drop-link"),
        (["--drop-link", "0@nan"], "drop-link"),
    ],
)
def test_virtual_crazyflie_refuses_values_that_never_act(extra, field):
    out = cli("virtual-crazyflie", "--count", "1", "--port", "29850", *extra)
    line = error_line(out)
    assert line.startswith(f"sqp-formation: error: {field}:"), out.stderr


def test_virtual_crazyflie_names_the_host_when_it_does_not_resolve():
    out = cli(
        "virtual-crazyflie", "--count", "1", "--port", "29850", "--host", "no.such.host.invalid"
    )
    line = error_line(out)
    assert line.startswith("sqp-formation: error: host:"), out.stderr


def test_missing_file_is_one_line_exit_2(tmp_path):
    out = cli("run", str(tmp_path / "absent.toml"))
    assert out.returncode == 2 and "absent.toml" in out.stderr


def test_run_writes_json_plot_and_gif(tmp_path):
    out = cli(
        "run",
        "obstacle",
        "--json",
        "m.json",
        "--plot",
        "p.png",
        "--animate",
        "a.gif",
        "--distance-plot",
        "d.png",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    m = json.loads((tmp_path / "m.json").read_text())
    for key in (
        "reached",
        "travel_time_s",
        "path_length_m",
        "energy",
        "step_time_ms",
        "solver_time_ms",
        "min_obstacle_clearance_m",
        "fallbacks",
    ):
        assert key in m
    for key in ("median", "mean", "p95", "max"):
        assert m["step_time_ms"][key] > 0 and m["solver_time_ms"][key] > 0
    assert m["reached"] and m["fallbacks"] == 0 and m["min_obstacle_clearance_m"] >= 0.31
    for name in ("p.png", "a.gif", "d.png"):
        assert (tmp_path / name).stat().st_size > 1000


def test_bench_prints_both_horizons_and_writes_json(tmp_path):
    out = cli("bench", "single", "--repeats", "1", "--json", "b.json", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    data = json.loads((tmp_path / "b.json").read_text())
    assert [r["horizon"] for r in data["results"]] == [20, 40]
    for row in data["results"]:
        assert {"median", "p95", "p99"} <= set(row["step_time_ms"]) and {"median", "p95"} <= set(
            row["solver_time_ms"]
        )
        phases = row["phases_ms"]
        assert set(phases) == {"linearise", "write", "solve", "check", "rest"}
        assert phases["solve"]["median"] == row["solver_time_ms"]["median"]
        assert row["outside_solver_ms"]["median"] > 0.0
    assert "ratio" in out.stdout and "phases median/p95" in out.stdout


def _refuse_constant(token):
    """``json.loads``'s hook for NaN, Infinity and -Infinity, which strict JSON has not."""
    raise ValueError(f"not strict JSON: {token}")


def test_bench_with_workers_times_the_same_robot_steps_and_reports_wall_time(tmp_path):
    rows = {}
    for workers in ("1", "2"):
        out = cli(
            "bench", "swap4", "--horizon", "10", "--repeats", "1", "--workers", workers,
            "--json", f"w{workers}.json", "--markdown", f"w{workers}.md", cwd=tmp_path,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr
        text = (tmp_path / f"w{workers}.json").read_text()
        rows[workers] = json.loads(text, parse_constant=_refuse_constant)["results"][0]
        assert f"with {workers} workers" in out.stdout or workers == "1"
    serial, parallel = rows["1"], rows["2"]
    assert serial["samples"] == parallel["samples"] > 0  # the same closed loop
    for row in (serial, parallel):
        assert 0.0 < row["wall_per_simulated_s"] < 100.0
        assert row["step_time_ms"]["median"] > row["solver_time_ms"]["median"] > 0.0
    # the phases stay in the workers: not measured, null in strict JSON (not a bare NaN)
    assert parallel["workers"] == 2 and parallel["phases_ms"]["rest"]["median"] is None
    assert serial["phases_ms"]["rest"]["median"] > 0.0
    assert "by phase" in (tmp_path / "w1.md").read_text()
    assert "by phase" not in (tmp_path / "w2.md").read_text()


def test_bench_refuses_bad_workers():
    out = cli("bench", "swap2", "--repeats", "1", "--workers", "0")
    assert out.returncode == 2
    assert out.stderr.strip() == "sqp-formation: error: workers: must be >= 1, got 0"


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["run", "circle", "--robots", "0"], "robots"),
        (["run", "random", "--robots", "0"], "robots"),
        (["run", "random", "--density", "-1"], "density"),
        (["run", "random", "--robots", "2", "--density", "inf"], "density"),
        (["run", "circle", "--robots", "99999999999999999999"], "robots: must be <= 65536"),
        (["run", "random", "--robots", "2", "--obstacles", "99999999999"], "obstacles"),
        (["run", "single", "--seeds", "99999999999999999999"], "seeds"),
        (["run", "single", "--horizon", "100000"], "controller.horizon: must be <= 65535"),
        (["run", "random", "--robots", "2", "--density", "1e300"], "density"),
        (["run", "random", "--robots", "50", "--density", "0.5"], "density"),
        (["run", "swap2", "--robots", "3"], "robots"),
        (["run", "swap2", "--sharing", "gossip"], "controller.avoidance.sharing"),
        (["run", "swap2", "--sharing", "exponential", "--rate", "1"], "controller.avoidance.rate"),
        (["run", "swap2", "--avoidance", "polite"], "controller.avoidance.mode"),
        (["run", "swap2", "--noise", "3"], "noise"),
        (["run", "swap2", "--seeds", "0"], "seeds"),
        (["run", "swap2", "--no-avoidance", "--avoidance", "buffered"], "avoidance"),
        (["run", "single", "--controller", "reference", "--solver", "piqp"], "solver"),
        (["run", "swap2", "--controller", "bvc", "--sharing", "full"], "sharing"),
        (["run", "swap2", "--fail-every", "3"], "async: --fail-every needs --async"),
        (["run", "swap2", "--async-margin", "0.5"], "async"),
        (["run", "swap2", "--max-message-age", "1"], "async"),
        (["run", "swap2", "--async", "--delay", "1e300"], "delay"),
        (["run", "swap2", "--async", "--async-margin", "1e300"], "async-margin"),
        (["run", "swap2", "--async", "--max-message-age", "inf"], "max-message-age"),
        (["bench", "single", "--rounds", "0"], "rounds: only with --against"),
        (["fly", "swap2", "--crazyflies", "cf.yaml", "--swarm", "abc"], "bridge: --swarm"),
        (["fly", "swap2", "--crazyflies", "cf.yaml", "--listen", "x"], "bridge: --listen"),
    ],
)
def test_bad_multi_robot_options(args, field):
    out = cli(*args)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in out.stderr


def test_overlapping_starts_and_start_in_obstacle_from_a_file(tmp_path):
    overlap = GOOD + "[[robots]]\nstart = [0.05, 0.0, 0.0]\ngoal = [0.0, 2.0, 0.0]\n"
    out = cli("run", write(tmp_path, overlap))
    assert out.returncode == 2 and "robots[1].start: overlaps robots[0]" in out.stderr
    inside = GOOD + "[[obstacles]]\nposition = [0.1, 0.0]\nradius = 0.3\n"
    out = cli("run", write(tmp_path, inside, "b.toml"))
    assert out.returncode == 2 and "robots[0].start: inside obstacles[0]" in out.stderr


def test_monte_carlo_run_writes_a_summary(tmp_path):
    out = cli(
        "run",
        "swap2",
        "--noise",
        "1",
        "--seeds",
        "2",
        "--json",
        "m.json",
        "--distance-plot",
        "d.png",
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr
    data = json.loads((tmp_path / "m.json").read_text())
    assert len(data["runs"]) == 2 and data["summary"]["runs"] == 2
    assert [r["seed"] for r in data["runs"]] == [0, 1]
    for key in (
        "collisions",
        "safety_intrusions",
        "min_separation_m",
        "shared_packages",
        "message_bytes",
        "deadlock",
        "mean_path_length_m",
    ):
        assert key in data["runs"][0]
    assert (tmp_path / "d.png").stat().st_size > 1000


def test_compare_prints_both_tables_and_writes_json_and_figure(tmp_path):
    scenario = write(tmp_path, "duration = 10.0\n" + GOOD)
    out, fig = tmp_path / "c.json", tmp_path / "c.png"
    r = cli(
        "compare",
        scenario,
        "--samples",
        "2",
        "--every",
        "3",
        "--json",
        str(out),
        "--plot",
        str(fig),
    )
    assert r.returncode == 0, r.stderr
    assert "open loop, 2 robot problems (2 solved by the reference)" in r.stdout
    assert "converged: SQP to a fixed point, QPs by clarabel at 1e-08" in r.stdout
    assert "path vs reference" in r.stdout
    data = json.loads(out.read_text())
    assert [row["step"] for row in data["open_loop"]] == [2, 5]
    s = data["summary"]
    # one robot and no obstacle: converged and reference are the same problem's optimum
    assert s["converged"]["cost_gap_max"] < 1e-3
    assert all(data["closed_loop"][name]["reached"] for name in ("rti", "converged", "reference"))
    assert s["speed_ratio_reference_over_rti"] > 1.0
    assert fig.stat().st_size > 10_000


def test_a_reader_that_stops_early_is_not_an_error():
    # `sqp-formation run ... | head -1`: the pipe closes before the rest is written
    argv = [EXE, "run", "swap2", "--seeds", "3"]
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    with processes.started(argv, **pipes) as proc:
        first = proc.stdout.readline()
        proc.stdout.close()
        err = proc.stderr.read()
        assert proc.wait(timeout=300) == 0
    assert first.startswith("swap2")
    assert err == ""


def test_an_input_file_that_cannot_be_read_is_one_line_naming_the_option():
    """/proc/self/mem exists and is a file, but reading it fails (EIO), as a device or a
    file without permission would: before, the line named no option ('error: : ...')."""
    assert error_line(cli("run", "/proc/self/mem")) == (
        "sqp-formation: error: scenario: cannot read /proc/self/mem: Input/output error"
    )
    assert "sweep: cannot read /proc/self/mem" in error_line(cli("sweep", "/proc/self/mem"))

"""``bench --against REV``: the same benchmark at a git revision and here, alternated."""

import json
import os
import subprocess
import sys

import pytest

from sims.bench_against import ROOT, step_minima, without_options
from tests import processes


def _cli(*args, cwd, tmpdir):
    exe = os.path.join(os.path.dirname(sys.executable), "sqp-formation")
    env = {**os.environ, "TMPDIR": str(tmpdir), "OMP_NUM_THREADS": "1"}
    return processes.run([exe, *args], cwd=cwd, env=env, timeout=600)


def _in_a_checkout() -> bool:
    try:
        found = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--verify", "HEAD"],
            capture_output=True,
            timeout=30,
        )
    except OSError:
        return False
    return found.returncode == 0


checkout = pytest.mark.skipif(not _in_a_checkout(), reason="needs the project's git checkout")


def test_the_comparisons_own_options_are_not_passed_on():
    argv = ["obstacle", "--horizon", "20", "--against", "HEAD~1", "--rounds=2", "--json", "a"]
    argv += ["--markdown=b.md", "--set", "solver.rho=0.2"]
    assert without_options(argv) == ["obstacle", "--horizon", "20", "--set", "solver.rho=0.2"]
    # argparse takes a unique prefix for the option: so does the filter
    argv = ["obstacle", "--again", "HEAD", "--rou", "2", "--mark", "m.md", "--repeats", "2"]
    assert without_options(argv) == ["obstacle", "--repeats", "2"]


@checkout
def test_against_head_runs_both_and_leaves_nothing_behind(tmp_path):
    temp = tmp_path / "tmp"
    temp.mkdir()
    args = ["bench", "single", "--horizon", "10", "--repeats", "2", "--against", "HEAD"]
    out = _cli(*args, "--rounds", "2", "--json", "a.json", cwd=tmp_path, tmpdir=temp)
    assert out.returncode == 0, out.stderr
    result = json.loads((tmp_path / "a.json").read_text())
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=30
    ).stdout.strip()
    assert result["against"] == head and result["rounds"] == 2
    (setting,) = result["settings"]
    assert (setting["scenario"], setting["horizon"], setting["solver"]) == ("single", 10, "osqp")
    assert len(setting["rounds"]) == 2
    # the order alternates: a drifting machine does not favour one side in every round
    assert [r["first"] for r in setting["rounds"]] == ["there", "here"]
    assert "(revision first)" in out.stdout and "(this first)" in out.stdout
    fastest = min(r["here_step_median_ms"] for r in setting["rounds"]) / min(
        r["there_step_median_ms"] for r in setting["rounds"]
    )
    assert setting["ratio_fastest"] == pytest.approx(fastest)
    for r in setting["rounds"]:
        assert r["there_step_median_ms"] > 0 and r["here_step_median_ms"] > 0
        assert r["ratio"] == pytest.approx(r["here_step_median_ms"] / r["there_step_median_ms"])
        assert r["ratio_min"] > 0  # each side's two repeats give a per-step minimum
    for side in ("there", "here"):  # over both rounds: four runs of one closed loop
        assert setting["step_min"][side]["runs"] == 4
    there, here = (setting["step_min"][s]["step_time_ms"]["median"] for s in ("there", "here"))
    assert setting["ratio_min_all"] == pytest.approx(here / there)
    assert "median ratio" in out.stdout and head[:12] in out.stdout
    assert "of the rounds' per-step minima" in out.stdout
    assert "per-step minima over all rounds" in out.stdout
    assert list(temp.iterdir()) == []  # the exported tree is removed


@checkout
def test_against_a_revision_without_the_per_step_minimum(tmp_path):
    # f9163b6 predates bench's per-step minimum: its rows still pair with ours, by their
    # setting, and the recorder's runs give its per-step minimum all the same
    args = ["bench", "single", "--horizon", "10", "--repeats", "2", "--against", "f9163b6"]
    out = _cli(*args, "--rounds", "1", "--json", "a.json", cwd=tmp_path, tmpdir=tmp_path)
    if out.returncode == 2 and "is not a commit" in out.stderr:
        pytest.skip("the checkout does not have f9163b6 (a shallow clone)")
    assert out.returncode == 0, out.stderr
    (setting,) = json.loads((tmp_path / "a.json").read_text())["settings"]
    assert setting["rounds"][0]["there_step_median_ms"] > 0
    assert setting["step_min"]["there"]["runs"] == 2
    assert setting["rounds"][0]["ratio_min"] == pytest.approx(setting["ratio_min_all"])


def test_step_minima_are_each_robot_steps_fastest_run():
    runs = [
        {"step": [3e-3, 1e-3, 2e-3], "solver": [1e-3, 0.5e-3, 1e-3], "fingerprint": "a"},
        {"step": [2e-3, 2e-3, 2e-3], "solver": [1e-3, 1e-3, 0.5e-3], "fingerprint": "a"},
    ]
    minima = step_minima(runs)
    assert minima["runs"] == 2
    assert minima["step_time_ms"]["median"] == pytest.approx(2.0)  # of 2, 1, 2 ms
    assert minima["outside_solver_ms"]["median"] == pytest.approx(1.0)  # of 1, 0.5, 1
    # one run is no minimum; runs of different lengths or trajectories are not one closed
    # loop, and a run without a fingerprint cannot be said to be
    assert step_minima(runs[:1]) is None
    assert step_minima([runs[0], {"step": [1e-3], "solver": [0.0], "fingerprint": "a"}]) is None
    assert step_minima([runs[0], {**runs[1], "fingerprint": "b"}]) is None
    assert step_minima([runs[0], {k: v for k, v in runs[1].items() if k != "fingerprint"}]) is None


@checkout
@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--against", "no-such-revision-anywhere"], "against"),
        (["--against", "HEAD", "--baseline", "casadi"], "against"),
        (["--against", "HEAD", "--rounds", "0"], "rounds"),
        (["--against", "HEAD", "--set", "solver.rho=-1"], "rho"),
        (["--against", "HEAD", "--horizon", "10", "--horizon", "0"], "horizon"),
    ],
)
def test_bad_against_options_are_one_line_exit_2(tmp_path, extra, field):
    out = _cli("bench", "single", "--repeats", "1", *extra, cwd=tmp_path, tmpdir=tmp_path)
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and field in lines[0], out.stderr
    assert "Traceback" not in out.stderr

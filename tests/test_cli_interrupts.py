"""Ctrl-C, output paths and damaged results files, through the installed console script.

A terminal's Ctrl-C sends SIGINT to the whole process group (the command and its worker
processes); each test here does the same to a command started in its own session, so the
signal reaches nothing else. One press must stop the command: a command still running 60 s
after the presses fails the test. (It did happen, to `compare` after about one press in
four: qpsolvers' Clarabel wrapper turned the KeyboardInterrupt into an error of the
solve, and OSQP's own SIGINT handler lost a press that came after its last check.)
"""

import csv
import json
import os
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

from sims.sweep import COLUMNS, ResultsFile
from tests import processes
from tests.processes import group_members
from tests.test_cli import EXE


def cli(*args, cwd=None, timeout=300):
    return processes.run([EXE, *args], cwd=cwd, timeout=timeout)


def interrupted(args, after_s: float, cwd, ready=None, presses=1) -> subprocess.CompletedProcess:
    """``args`` run in a session of their own, SIGINT to its process group after
    ``after_s`` seconds (and once ``ready()`` holds, polled for up to 120 s), ``presses``
    times 20 ms apart; the command must then exit within 60 s. The group is killed at the
    end; the result's ``left`` lists its processes (the command's workers) still alive 5 s
    after the command exited."""
    process = subprocess.Popen(
        [EXE, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=cwd,
        start_new_session=True,
    )
    try:
        time.sleep(after_s)
        deadline = time.monotonic() + 120.0
        while ready is not None and not ready() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert process.poll() is None, "finished before the interrupt: make it longer"
        for press in range(presses):
            if press:
                time.sleep(0.02)
            os.killpg(process.pid, signal.SIGINT)
        try:
            out, err = process.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{args[0]} went on for 60 s after {presses} Ctrl-C")
    finally:
        left = None
        if process.poll() is not None:  # a worker may take a moment to see its parent gone
            end = time.monotonic() + 5.0
            while (left := group_members(process.pid)) and time.monotonic() < end:
                time.sleep(0.05)
        processes.kill_group(process)
    done = subprocess.CompletedProcess(process.args, process.returncode, out, err)
    done.left = left  # the command's processes still alive after it exited (its workers)
    return done


@pytest.mark.parametrize(
    "args",
    [
        ["run", "circle", "--robots", "16", "--seeds", "3"],
        ["run", "circle", "--robots", "32", "--workers", "2"],
        ["compare", "swap4", "--samples", "30"],
        ["bench", "swap4", "--horizon", "20", "--repeats", "20"],
        ["faults", "--scenarios", "swap2", "--seeds", "40", "--workers", "2"],
    ],
    ids=["run", "run-workers", "compare", "bench", "faults-workers"],
)
@pytest.mark.parametrize("presses", [1, 2])
def test_ctrl_c_stops_a_command_with_one_line_and_status_130(args, presses, tmp_path):
    """Pressed twice, the second must not interrupt the stopping: no "Exception ignored"
    traceback, no death by the signal in the middle of the exit."""
    out = interrupted(args, 3.0, tmp_path, presses=presses)
    assert out.returncode == 130, out.stderr
    assert out.stderr.strip().splitlines() == [f"sqp-formation: {args[0]} interrupted"]
    assert out.left == [], "a worker outlived the command"
    assert "Solver interrupted" not in out.stdout  # OSQP's own handler never saw the press


def test_ctrl_c_stops_a_parallel_sweep_at_once_and_a_resume_runs_the_rest(tmp_path):
    """The workers ignore the signal and are stopped by the sweep's own process: no
    worker's traceback, no trial recorded as failed because its worker died, and the
    trials that were running are run by the resume. Ctrl-C is pressed twice: the second
    must not turn the stop into a traceback."""
    grid = ["--scenarios", "swap2", "--methods", "full,exp2", "--horizons", "10"]
    args = ["sweep", *grid, "--seeds", "100", "--workers", "2", "--no-progress"]
    results = tmp_path / "r.csv"

    def some_rows() -> bool:  # interrupted mid-sweep, whatever the machine's speed
        return results.exists() and results.read_bytes().count(b"\n") >= 4

    out = interrupted([*args, "--results", "r.csv"], 0.0, tmp_path, ready=some_rows, presses=2)
    assert out.returncode == 130, out.stderr
    assert out.left == [], "a worker outlived the sweep"
    assert out.stderr.strip().splitlines() == [
        "sqp-formation: sweep interrupted; finished trials are in r.csv, "
        "run the same command again to resume"
    ]
    with results.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert 0 < len(rows) < 200 and all(r["status"] == "ok" for r in rows)
    again = cli(*args, "--results", "r.csv", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert f"{len(rows)} already done, {200 - len(rows)} run now (0 failed)" in again.stdout


def _row(trial_id: str) -> list[str]:
    values = {"trial_id": trial_id, "scenario": "swap2", "status": "ok"}
    return [values.get(column, "") for column in COLUMNS]


def test_a_line_that_is_not_a_whole_row_is_dropped_and_the_rows_after_it_are_kept(tmp_path, capsys):
    """An unclosed quote used to swallow every row after it (a plain CSV reader reads
    them as one value), so they were run again at every resume; now the line alone goes,
    with a warning, and the other lines stay byte for byte."""
    path = tmp_path / "r.csv"
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(COLUMNS)
        writer.writerow(_row("a"))
    good = path.read_bytes()
    with path.open("a", newline="") as f:
        f.write('b,swap2,"torn\r\n')  # an unclosed quote, then two whole rows
        writer = csv.writer(f)
        writer.writerow(_row("c"))
        writer.writerow(_row("d"))
    results = ResultsFile(path)
    assert sorted(results.done) == ["a", "c", "d"]
    assert "dropped 1 line(s)" in capsys.readouterr().err
    with path.open(newline="") as f:
        assert [r["trial_id"] for r in csv.DictReader(f)] == ["a", "c", "d"]
    assert path.read_bytes().startswith(good)
    assert sorted(ResultsFile(path).done) == ["a", "c", "d"]  # nothing more to drop


def test_a_row_whose_quoted_value_holds_a_line_break_is_one_row(tmp_path):
    path = tmp_path / "r.csv"
    row = _row("a")
    row[COLUMNS.index("error")] = "two\nlines"
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(COLUMNS)
        writer.writerow(row)
        writer.writerow(_row("b"))
    before = path.read_bytes()
    assert sorted(ResultsFile(path).done) == ["a", "b"]
    assert path.read_bytes() == before


SWEEP = ["sweep", "--scenarios", "swap2", "--methods", "full", "--horizons", "5", "--seeds", "1"]


@pytest.mark.parametrize(
    "args, expected",
    [
        (["run", "swap2", "--animate", "x.txt"], "animate: x.txt: the suffix must be one of"),
        (
            [*SWEEP, "--results", "afile/s.csv"],
            "results: afile/s.csv: afile is a file, not a directory",
        ),
        (
            [*SWEEP, "--results", "adir"],
            "results: adir is a directory: give a file name",
        ),
        (["report", "r.csv", "--out", "afile/sub"], "out: afile is a file, not a directory"),
        (["run", "swap2", "--json", "/dev/full"], "/dev/full: No space left on device"),
        (["tune", "swap2", "--vary", "solver.eps_rel=1e-3", "--seeds", "100000"], "--seeds"),
        (
            ["tune", "swap2", "--vary", "solver.eps_rel=1e-3", "--out", "afile"],
            "--out: afile is a file, not a directory",
        ),
    ],
    ids=["animate", "results-under-file", "results-dir", "report-out", "full-disk", "seeds", "out"],
)
def test_an_output_that_cannot_be_written_is_one_line_naming_it(args, expected, tmp_path):
    (tmp_path / "afile").write_text("")
    (tmp_path / "adir").mkdir()
    with (tmp_path / "r.csv").open("w", newline="") as f:
        csv.writer(f).writerow(COLUMNS)
    out = cli(*args, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], out.stderr


def test_a_huge_sample_count_compares_every_sampled_step_the_run_has(tmp_path):
    """The sampled steps are tested, not listed (a set of 1e9 of them ran out of memory):
    swap2 (28 steps) sampled every 20 steps from step 2 has steps 2 and 22."""
    args = ("compare", "swap2", "--samples", "1000000000", "--every", "20", "--json", "c.json")
    out = cli(*args, cwd=tmp_path, timeout=120)
    assert out.returncode == 0, out.stderr
    rows = json.loads((tmp_path / "c.json").read_text())["open_loop"]
    assert sorted({row["step"] for row in rows}) == [2, 22]


def test_a_scheduler_address_where_something_else_answers_is_one_line(tmp_path):
    """A server on 127.0.0.1 that answers with garbage: its reply was read as a Dask frame
    length (3 EiB), a MemoryError traceback."""
    pytest.importorskip("distributed")
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    stop = threading.Event()

    def answer():
        server.settimeout(0.2)
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            with conn:
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\n\r\n" * 4)

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    try:
        out = cli(
            "sweep",
            *("--scenarios", "swap2", "--methods", "full", "--horizons", "5", "--seeds", "1"),
            *("--scheduler", f"tcp://127.0.0.1:{port}", "--no-progress", "--results", "j.csv"),
            cwd=tmp_path,
            timeout=120,
        )
    finally:
        stop.set()
        thread.join(timeout=5)
        server.close()
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"sqp-formation: error: scheduler: cannot reach a Dask scheduler at tcp://127.0.0.1:{port}"
    ), out.stderr


WORKERS_AND_SCHEDULER = ["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]


@pytest.mark.parametrize(
    "args, field",
    [
        (["run", "swap2", "--set", "horizon=5", "--horizon", "10"], "horizon"),
        (["bench", "swap2", "--set", "horizon=5", "--horizon", "10"], "horizon"),
        (["run", "swap2", "--set", 'solver.backend="piqp"', "--solver", "osqp"], "solver"),
        ([*SWEEP, *WORKERS_AND_SCHEDULER], "workers"),
        (["tune", "swap2", "--vary", "solver.eps_rel=1e-3", *WORKERS_AND_SCHEDULER], "--workers"),
        (["faults", "--scenarios", "swap2", "--seeds", "100000000"], "seeds"),
    ],
    ids=["run-horizon", "bench-horizon", "solver", "sweep-workers", "tune-workers", "faults"],
)
def test_options_that_contradict_each_other_or_too_many_seeds_are_one_line(args, field, tmp_path):
    """Options that contradict each other are refused rather than one silently winning
    (``--set horizon`` lost to ``--horizon``); ``faults --seeds`` has the seeds cap."""
    out = cli(*args, cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"sqp-formation: error: {field}:"), out.stderr


def test_bench_with_set_horizon_times_that_horizon(tmp_path):
    """Without ``--horizon``, ``bench``'s default horizons (20 and 40) used to override
    ``--set horizon`` silently."""
    args = ("bench", "swap2", "--set", "horizon=7", "--repeats", "1", "--json", "b.json")
    out = cli(*args, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    rows = json.loads((tmp_path / "b.json").read_text())["results"]
    assert [row["horizon"] for row in rows] == [7]


def test_ctrl_c_while_the_command_starts_is_one_line_and_status_130(tmp_path):
    """During the first few tenths of a second the CLI is still being imported (numpy,
    scipy.sparse, OSQP), before ``sims.cli.main`` can catch anything: the console script
    (``sims.console``) catches it there."""
    out = interrupted(["run", "swap4"], 0.15, tmp_path)
    assert out.returncode == 130, out.stderr
    assert out.stderr.strip().splitlines() in (
        ["sqp-formation: interrupted while starting"],
        ["sqp-formation: run interrupted"],  # a machine that imports it all in 0.15 s
    )


def threads_taking_sigint(pid: int) -> list[str]:
    """The threads of process ``pid`` but its main one that do not block SIGINT (so that
    the kernel may give them a Ctrl-C), as ``"pid/tid name"``, from /proc; none when the
    process is gone. (The main thread blocks it only while OSQP solves.)"""
    found = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return found
    for task in tasks:
        if int(task.name) == pid:
            continue
        try:
            lines = (task / "status").read_text().splitlines()
        except OSError:  # ended meanwhile
            continue
        fields = dict(line.split(":\t", 1) for line in lines if ":\t" in line)
        if not int(fields["SigBlk"], 16) & (1 << (signal.SIGINT - 1)):
            found.append(f"{pid}/{task.name} {fields['Name']}")
    return found


def test_the_threads_a_command_starts_as_it_imports_do_not_take_a_ctrl_c(tmp_path):
    """The console script imports the CLI with SIGINT blocked, so the threads started then
    (OpenBLAS's pool, on a machine of more than one core) inherit the block and the
    terminal's Ctrl-C goes to the main thread, which holds it while OSQP solves (before,
    such a thread took it and met OSQP's handler: 'Solver interrupted')."""
    argv = [EXE, "bench", "swap4", "--horizon", "20", "--repeats", "20"]
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "cwd": tmp_path}
    with processes.started(argv, **quiet) as process:
        time.sleep(3.0)  # imported and stepping (the run takes several seconds)
        assert process.poll() is None, "finished before the check: make it longer"
        assert threads_taking_sigint(process.pid) == []

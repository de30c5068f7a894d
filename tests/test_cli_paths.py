"""Output paths as the user typed them, and ``run --seeds``'s JSON when it is interrupted.

``argparse``'s ``type=Path`` reads ``''`` as ``.`` and drops a final ``/``: ``--json ''``
was refused naming ``.``, ``--json x.json/`` wrote ``x.json``, and ``report --out ''``
wrote into the current directory. Every output path option of every command is checked
as given (``sims.cli.OUTPUT_PATHS``).
"""

import json
import subprocess

import pytest

from sims.cli import main
from tests import processes
from tests.test_cli import EXE, _refuse_constant, cli, error_line
from tests.test_cli_interrupts import interrupted
from tests.test_report import _rows, _write

# each command with an input that is refused after the options are read (an unknown
# scenario, a missing file): a path that passes the option's check must not start anything
COMMANDS = {
    "run": ["run", "nosuch"],
    "compare": ["compare", "nosuch"],
    "bench": ["bench", "nosuch"],
    "sweep": ["sweep", "nosuch"],
    "report": ["report", "nosuch.csv"],
    "tune": ["tune", "nosuch", "--vary", "solver.eps_rel=1e-3"],
    "launch": ["launch", "nosuch"],
    "agent": ["agent", "nosuch", "--id", "0"],
    "world": ["world", "nosuch"],
    "faults": ["faults", "--scenarios", "nosuch"],
    "fly": ["fly", "nosuch", "--crazyflies", "nosuch.yaml"],
    "virtual-crazyflie": ["virtual-crazyflie", "--count", "0"],
}
FILE_OPTIONS = [
    ("run", "--json"),
    ("run", "--plot"),
    ("run", "--distance-plot"),
    ("run", "--animate"),
    ("run", "--formation-plot"),
    ("run", "--graph-plot"),
    ("compare", "--json"),
    ("compare", "--plot"),
    ("bench", "--json"),
    ("bench", "--markdown"),
    ("sweep", "--results"),
    ("tune", "--results"),
    ("launch", "--json"),
    ("launch", "--trace"),
    ("agent", "--stats"),
    ("world", "--json"),
    ("world", "--trace"),
    ("faults", "--json"),
    ("faults", "--markdown"),
    ("fly", "--json"),
    ("fly", "--plot"),
    ("virtual-crazyflie", "--json"),
]
DIR_OPTIONS = [("report", "--out"), ("tune", "--out"), ("fly", "--cache")]


def _refused(argv, capsys) -> str:
    """The one stderr line of ``main(argv)`` refused by the parser (exit status 2)."""
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


@pytest.mark.parametrize("command, option", FILE_OPTIONS + DIR_OPTIONS)
def test_an_empty_output_path_is_refused_naming_the_option(command, option, tmp_path, capsys):
    line = _refused([*COMMANDS[command], option, ""], capsys)
    assert line.startswith(f"sqp-formation {command}: error: argument {option}: needs a")
    assert line.endswith("got an empty name") or line.endswith("(give . for here)")


@pytest.mark.parametrize("text", ["out.x/", "out.x/.", "out.x/.."])
@pytest.mark.parametrize("command, option", FILE_OPTIONS)
def test_an_output_file_that_names_a_directory_is_refused(
    command, option, text, tmp_path, capsys, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    line = _refused([*COMMANDS[command], option, text], capsys)
    assert line == (
        f"sqp-formation {command}: error: argument {option}: needs a file name, "
        f"got {text!r} (names a directory)"
    )
    assert list(tmp_path.iterdir()) == []  # not written under another name


def test_the_console_script_refuses_an_empty_json_in_one_line():
    line = error_line(cli("run", "swap2", "--json", ""))
    assert line == "sqp-formation run: error: argument --json: needs a file name, got an empty name"


def test_report_out_empty_writes_nothing_into_the_current_directory(tmp_path):
    _write(tmp_path / "r.csv", _rows())
    line = error_line(cli("report", "r.csv", "--out", "", cwd=tmp_path))
    assert line.startswith("sqp-formation report: error: argument --out: needs a directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.csv"]
    assert cli("report", "r.csv", "--out", ".", cwd=tmp_path).returncode == 0  # asked for
    assert (tmp_path / "report.md").is_file()


def _strict(path) -> dict:
    return json.loads(path.read_text(), parse_constant=_refuse_constant)


def _interrupted_with_its_json(args: list[str], path, cwd) -> tuple[object, dict]:
    """``args`` (writing ``path`` as it goes) interrupted once ``path`` holds a finished
    run: the process's result and the file, read as strict JSON. The command must exit
    130 and leave no temporary file beside ``path``."""

    def a_run_written() -> bool:
        try:
            return bool(_strict(path)["runs"])
        except (OSError, ValueError):  # not yet there, or caught while it is written
            return False

    out = interrupted(args, 0.0, cwd, ready=a_run_written)
    assert out.returncode == 130, out.stderr
    assert sorted(p.name for p in cwd.iterdir()) == [path.name]
    return out, _strict(path)


def test_run_seeds_interrupted_keeps_the_finished_seeds_in_its_json(tmp_path):
    """The file is written as the seeds finish, as a sweep appends each trial to its
    CSV: a Ctrl-C leaves it valid with the seeds finished, marked ``partial``; a run that
    finishes writes it as it always did."""
    path = tmp_path / "r.json"
    args = ["run", "circle", "--robots", "16", "--seeds", "5", "--json", "r.json"]
    out, record = _interrupted_with_its_json(args, path, tmp_path)
    done = len(record["runs"])
    assert 1 <= done < 5
    assert out.stderr.strip().splitlines() == [
        f"sqp-formation: run interrupted; {done} of 5 seeds finished, in r.json"
    ]
    assert record["partial"] == {"seeds_finished": done, "seeds": 5}
    assert record["summary"]["runs"] == done
    assert [r["seed"] for r in record["runs"]] == list(range(done))
    assert out.stdout.count("circle seed ") <= done  # printed after it is in the file
    whole = cli("run", "swap2", "--seeds", "2", "--json", "r.json", cwd=tmp_path)
    assert whole.returncode == 0, whole.stderr
    record = _strict(path)  # as before: no mark once every seed is in
    assert list(record) == ["runs", "summary"] and record["summary"]["runs"] == 2


@pytest.mark.parametrize("workers", ["1", "2"])
def test_faults_interrupted_keeps_the_finished_runs_in_its_json(tmp_path, workers):
    """``faults --json`` is written again after every run, as ``run --seeds``'s is: a
    Ctrl-C leaves the cells and runs finished, marked ``partial``, with workers too."""
    args = ["faults", "--scenarios", "swap4", "--seeds", "200", "--loss", "0", "--delay", "0"]
    args += ["--workers", workers, "--json", "f.json"]
    out, record = _interrupted_with_its_json(args, tmp_path / "f.json", tmp_path)
    done = len(record["runs"])
    assert 1 <= done < 200
    assert out.stderr.strip().splitlines() == [
        f"sqp-formation: faults interrupted; {done} of 200 runs finished, in f.json"
    ]
    assert record["partial"] == {"runs_finished": done, "runs": 200}
    assert [cell["runs"] for cell in record["cells"]] == [done]


def test_json_to_stdout_sent_to_a_file_is_written_once_into_that_file(tmp_path):
    """``--json /dev/stdout > out.txt``: /dev/stdout resolves to out.txt, and renaming a
    rewritten record over it deleted the shell's file (the printed lines lost, the record
    in a new file named 'out.txt (deleted)'). It is written once, at the end, after the
    printed lines."""
    out_path = tmp_path / "out.txt"
    with out_path.open("w") as out:
        argv = [EXE, "run", "swap2", "--seeds", "2", "--json", "/dev/stdout"]
        with processes.started(argv, stdout=out, stderr=subprocess.PIPE, cwd=tmp_path) as proc:
            _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]
    text = out_path.read_text()
    assert text.count("swap2 seed ") == 2
    record = json.loads(text[text.index("\n{") :], parse_constant=_refuse_constant)
    assert record["summary"]["runs"] == 2 and "partial" not in record

"""The command line's JSON files are strict JSON: a number that is not finite is null."""

import itertools
import json
import math
import os
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sims import json_out
from tests import processes


def _strict(text: str):
    def refuse(token):
        raise ValueError(token)

    return json.loads(text, parse_constant=refuse)


def test_non_finite_numbers_at_any_depth_are_null():
    data = {
        "median": float("nan"),
        "p95": math.inf,
        "rows": [{"x": -math.inf, "y": 1.5}, (np.float64("nan"), np.int64(3))],
        "array": np.array([1.0, np.nan]),
        "name": "n/a",
        "none": None,
        "flag": True,
    }
    back = _strict(json_out.dumps(data))
    assert back == {
        "median": None,
        "p95": None,
        "rows": [{"x": None, "y": 1.5}, [None, 3]],
        "array": [1.0, None],
        "name": "n/a",
        "none": None,
        "flag": True,
    }


def test_plain_json_refuses_what_json_out_writes_strictly():
    # the defect this module removes: json.dumps writes a bare NaN token
    with pytest.raises(ValueError, match="NaN"):
        _strict(json.dumps({"median": float("nan")}))
    assert _strict(json_out.dumps({"median": float("nan")})) == {"median": None}


@given(
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
        lambda inner: (
            st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4)
        ),
        max_leaves=20,
    )
)
def test_finite_values_are_kept_and_the_text_is_always_strict(data):
    back = _strict(json_out.dumps(data, indent=None))

    def expected(v):
        if isinstance(v, float):
            return v if math.isfinite(v) else None
        if isinstance(v, list):
            return [expected(x) for x in v]
        if isinstance(v, dict):
            return {k: expected(x) for k, x in v.items()}
        return v

    assert back == expected(data)


def test_write_ends_with_a_newline(tmp_path):
    path = tmp_path / "out.json"
    json_out.write(path, {"a": math.nan})
    assert path.read_text() == '{\n  "a": null\n}\n'


def test_rewrite_replaces_the_whole_file_and_keeps_a_link(tmp_path, monkeypatch):
    """``rewrite`` writes beside the file and renames over it: at the rename the file still
    holds the old whole document and the new one is whole beside it; no temporary file is
    left, the file keeps its permissions, and a link to the file stays a link."""
    target = tmp_path / "runs.json"
    link = tmp_path / "latest.json"
    target.write_text("{}\n")
    target.chmod(0o640)
    link.symlink_to(target)
    renames = []
    replace = os.replace

    def checked(src, dst):
        renames.append((_strict(Path(dst).read_text()), _strict(Path(src).read_text())))
        replace(src, dst)

    monkeypatch.setattr(json_out.os, "replace", checked)
    for n in range(3):
        json_out.rewrite(link, {"runs": list(range(n))})
        assert _strict(target.read_text()) == {"runs": list(range(n))}
    docs = [{}, {"runs": []}, {"runs": [0]}, {"runs": [0, 1]}]
    assert renames == list(itertools.pairwise(docs))
    assert link.is_symlink() and stat.S_IMODE(target.stat().st_mode) == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest.json", "runs.json"]


def _stdout_to(path, argv) -> subprocess.CompletedProcess:
    """``argv`` run with its stdout sent to the file ``path`` (as ``> path`` does)."""
    with path.open("w") as out:
        with processes.started(argv, stdout=out, stderr=subprocess.PIPE, text=True) as proc:
            _, err = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(argv, proc.returncode, "", err)


def test_only_a_regular_file_that_is_not_stdout_is_rewritable(tmp_path):
    """/dev/stdout sent to a file by the shell names that file; renaming over it deleted
    the shell's file and lost the output, so it is written once instead. A regular file
    anywhere else, /dev/shm included, is rewritable; a pipe is not."""
    regular = tmp_path / "r.json"
    regular.write_text("{}")
    (tmp_path / "link.json").symlink_to(regular)
    assert json_out.rewritable(regular) and json_out.rewritable(tmp_path / "link.json")
    assert json_out.rewritable(tmp_path / "missing.json")
    out = tmp_path / "out.txt"
    code = (
        "import sys; from sims import json_out\n"
        "print(json_out.rewritable('/dev/stdout'), json_out.rewritable(sys.argv[1]),"
        " file=sys.stderr)\n"
    )
    done = _stdout_to(out, [sys.executable, "-c", code, str(out)])
    assert done.stderr.split() == ["False", "False"], done.stderr  # stdout, by either name
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    assert not json_out.rewritable(fifo)
    if Path("/dev/shm").is_dir():
        shm = Path(tempfile.mkdtemp(dir="/dev/shm"))
        try:
            assert json_out.rewritable(shm / "x.json")
            json_out.write(shm / "x.json", {"a": 1})
            json_out.write(shm / "x.json", {"a": 2})  # written anew, not appended to
            assert _strict((shm / "x.json").read_text()) == {"a": 2}
        finally:
            shutil.rmtree(shm)


def test_write_to_stdout_goes_through_the_stream_between_what_is_printed(tmp_path):
    """``--json /dev/stdout > out.txt``: the record lands between the lines printed before
    and after it, and truncates nothing."""
    code = (
        "from sims import json_out\n"
        "print('before')\n"
        "json_out.write('/dev/stdout', {'a': 1})\n"
        "print('after')\n"
    )
    path = tmp_path / "out.txt"
    done = _stdout_to(path, [sys.executable, "-c", code])
    assert done.returncode == 0, done.stderr
    assert path.read_text() == 'before\n{\n  "a": 1\n}\nafter\n'


def test_rewrite_and_the_runs_file_hold_ctrl_c_while_they_write(tmp_path, monkeypatch):
    """A press during a rewrite waits for the rename, and one during RunsFile's write for
    its count too: the file and the count the message gives always agree."""
    held = []
    replace = os.replace

    def spy(src, dst):
        held.append(signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, ()))
        replace(src, dst)

    def record(runs, total):
        held.append(signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, ()))
        return {"runs": list(runs)}

    monkeypatch.setattr(json_out.os, "replace", spy)
    json_out.rewrite(tmp_path / "a.json", {})
    runs = json_out.RunsFile(tmp_path / "b.json", 2, record)
    runs.add(1)
    assert held == [True, True, True]
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, ())


def test_runs_file_writes_the_first_run_then_when_due_and_all_at_the_end(tmp_path, monkeypatch):
    path = tmp_path / "r.json"
    record = lambda runs, total: {"runs": list(runs), "of": total}  # noqa: E731
    clock = iter(range(1000))  # a second per reading: each write takes 1 s
    monkeypatch.setattr(json_out.time, "monotonic", lambda: float(next(clock)))
    monkeypatch.setattr(json_out, "REWRITE_EVERY", 1e9)  # after the first, none falls due
    runs = json_out.RunsFile(path, 3, record)
    runs.write()
    assert not path.exists() and runs.written == 0  # nothing to write yet
    runs.add("a")
    assert _strict(path.read_text()) == {"runs": ["a"], "of": 3} and runs.written == 1
    runs.add("b")
    assert _strict(path.read_text())["runs"] == ["a"] and runs.written == 1
    runs.write()
    assert _strict(path.read_text())["runs"] == ["a", "b"] and runs.written == 2


def test_rewrite_of_an_unwritable_place_names_the_file(tmp_path):
    missing = tmp_path / "missing" / "runs.json"
    with pytest.raises(OSError, match=r"runs\.json"):
        json_out.rewrite(missing, {"runs": []})

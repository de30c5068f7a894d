"""Child processes for the tests, each in a session (and process group) of its own.

``subprocess.run(..., timeout=)`` and ``Popen.kill`` end only the process a test started. A
sweep's or a tune's pool workers, a launch's agents and a ``bench --against`` worktree's
runs are that process's children: left alone they outlive the test, and on a timeout they
keep its pipes open, so that ``communicate`` never returns. Here the whole group is killed
when the test is done with it (at its end, on a timeout and on a failed assertion), and so
are the descendants of a process still running then, which a launch starts in sessions of
their own.
"""

import os
import signal
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path


def _stats() -> Iterator[tuple[int, list[str]]]:
    """(pid, the fields of /proc/pid/stat after the command's name) of every process."""
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue  # gone meanwhile
            yield int(entry.name), stat.rsplit(")", 1)[1].split()


def children_of(pid: int) -> list[int]:
    """Pids whose parent is ``pid``."""
    return [child for child, fields in _stats() if int(fields[1]) == pid]


def group_members(pgid: int) -> list[int]:
    """Pids of the live (not zombie) processes of the process group ``pgid``."""
    return [pid for pid, fields in _stats() if int(fields[2]) == pgid and fields[0] != "Z"]


def descendants_of(pid: int) -> list[int]:
    """Every pid below ``pid`` in the process tree, parents before their children."""
    found, frontier = [], [pid]
    while frontier:
        below = [c for p in frontier for c in children_of(p)]
        found += below
        frontier = below
    return found


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL to every process left in the group ``proc`` leads and, while ``proc`` runs,
    to its descendants in other sessions (as found a moment before); then reap ``proc``.

    The group's id is ``proc``'s pid; Linux gives no new process that id while ``proc`` or
    any member of its group lives. Once both are gone, a new process could in principle get
    the id before this runs; the kill then finds it only if it leads a group of that id.
    """
    below = descendants_of(proc.pid) if proc.poll() is None else []
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass  # no member is left (ESRCH), or only a zombie leader
    for pid in below:
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        pass  # unkillable (uninterruptible sleep): nothing more a test can do


@contextmanager
def started(argv: Sequence[str], **popen: object) -> Iterator[subprocess.Popen]:
    """``Popen(argv, **popen)`` in a new session; its whole group is killed on leaving."""
    proc = subprocess.Popen(list(argv), start_new_session=True, **popen)
    try:
        yield proc
    finally:
        kill_group(proc)
        for stream in (proc.stdin, proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def run(
    argv: Sequence[str],
    *,
    timeout: float,
    cwd: object = None,
    env: dict[str, str] | None = None,
    check: bool = False,
) -> subprocess.CompletedProcess:
    """As ``subprocess.run(argv, capture_output=True, text=True, timeout=timeout)``, with
    the process group killed when the command ends or times out (``TimeoutExpired``)."""
    with started(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd, env=env
    ) as proc:
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            kill_group(proc)
            proc.communicate(timeout=30)  # the group is gone: its pipes close
            raise
    done = subprocess.CompletedProcess(list(argv), proc.returncode, out, err)
    if check:
        done.check_returncode()
    return done

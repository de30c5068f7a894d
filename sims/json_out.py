"""The JSON files the command line writes: strict JSON (RFC 8259).

Python's ``json`` writes a float that is not finite as the bare tokens ``NaN``,
``Infinity`` and ``-Infinity``, which no strict reader accepts (``jq``, JavaScript's
``JSON.parse``, serde). Our results mean "not measured" or "none" by such a number: the
phases of robots stepped in worker processes, the statistics of an empty sample. They are
written as ``null`` here, as the metrics already write ``null`` for "n/a". Files of
earlier revisions, with the bare tokens, still read with ``json.loads``.
"""

import json
import math
import os
import signal
import stat
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from sims.interrupts import ReportedInterrupt, interrupted
from sqp_formation import sigint


def finite_or_null(value):
    """``value`` with every float that is not finite, at any depth, replaced by None.

    Dicts, lists and tuples are rebuilt (tuples as lists, as ``json`` writes them) and
    numpy scalars and arrays become Python numbers and lists; anything else is returned
    as it is.
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_or_null(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_or_null(v) for v in value]
    if isinstance(value, np.ndarray | np.generic):
        return finite_or_null(value.tolist())
    return value


def dumps(data, indent: int | None = 2) -> str:
    """``data`` as strict JSON text (``finite_or_null``; ``json.dumps``'s ``indent``)."""
    return json.dumps(finite_or_null(data), indent=indent, allow_nan=False)


def write(path: Path, data, indent: int | None = 2) -> None:
    """Write ``data`` to ``path`` as strict JSON text and a final newline; an error of the
    write names ``path`` (a full disk reports no file name of its own).

    A path that names this process's standard output or error (``/dev/stdout``, whatever
    the shell sent it to) is written through that stream, after what the command printed
    and before what it prints next: opened anew, it would truncate a file the shell sent
    stdout to, and the stream's own later writes, at their old offset, would overwrite it.
    """
    text = dumps(data, indent) + "\n"
    try:
        stream = _standard_stream(path)
        if stream is not None:
            stream.write(text)
            stream.flush()
        else:
            Path(path).write_text(text)
    except OSError as err:
        raise OSError(err.errno, err.strerror, str(path)) from None


def _standard_stream(path: Path):
    """``sys.stdout`` or ``sys.stderr`` if ``path`` names the same file as file descriptor
    1 or 2 (device and inode), else None."""
    try:
        named = os.stat(path)
    except OSError:
        return None
    for stream, fd in ((sys.stdout, 1), (sys.stderr, 2)):
        try:
            open_file = os.fstat(fd)
        except OSError:
            continue
        if (named.st_dev, named.st_ino) == (open_file.st_dev, open_file.st_ino):
            return stream
    return None


def rewritable(path: Path) -> bool:
    """Whether ``path`` can be rewritten by ``rewrite``: it is missing or a regular file,
    in a directory this process may write to, and it is not this process's standard
    output or error. Not ``/dev/stdout`` sent to a file by the shell: renaming over that
    file would leave the shell writing to a deleted one, and the output lost."""
    target = os.path.realpath(path)
    if not os.access(os.path.dirname(target) or ".", os.W_OK):
        return False  # the file beside it cannot be made: written once, at the end
    try:
        return stat.S_ISREG(os.stat(target).st_mode) and _standard_stream(target) is None
    except FileNotFoundError:
        return True


def rewrite(path: Path, data, indent: int | None = 2) -> None:
    """Write ``data`` as ``write`` does to a file beside ``path``, then rename it over
    ``path``, with Ctrl-C held (``sqp_formation.sigint.held``): a file rewritten as results
    come in is always one whole document, the old or the new, even if the process is
    killed meanwhile (the rename is atomic), and a press raises ``KeyboardInterrupt`` once
    it is done. The new file is made with the old one's permissions (not its owner);
    ``path`` must be ``rewritable``."""
    path = Path(os.path.realpath(path))  # a link keeps pointing at the file
    partial = path.with_name(f".{path.name}.partial")
    text = dumps(data, indent) + "\n"
    mode = stat.S_IMODE(path.stat().st_mode) if path.exists() else 0o666  # less the umask
    with sigint.held():
        try:
            fd = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
            with os.fdopen(fd, "w") as out:
                out.write(text)
            os.replace(partial, path)
        except OSError as err:
            partial.unlink(missing_ok=True)
            raise OSError(err.errno, err.strerror, str(path)) from None


REWRITE_EVERY = 10
"""``RunsFile`` spends at most about 1 / ``REWRITE_EVERY`` of a command's time rewriting its
file: after a rewrite that took t seconds, the next waits at least ``REWRITE_EVERY`` t."""


class RunsFile:
    """The runs of a command that finish one by one (``run --seeds``, ``faults``), and
    the JSON file that holds them: rewritten (``rewrite``) as they finish, after the first
    run, then no more often than ``REWRITE_EVERY`` asks, and in whole at the end and on a
    Ctrl-C (``reporting``). A Ctrl-C so keeps every finished run, a kill the runs written.

    Parameters
    ----------
    path : the file (``rewritable``), or None: the runs are only kept (``runs``)
    total : how many runs the command will make
    record : the document of the runs finished: ``record(runs, total)``, a dict that marks
        itself partial when ``len(runs) < total``
    """

    def __init__(self, path: Path | None, total: int, record):
        self.path, self.total, self.record = path, total, record
        self.runs: list = []
        self.written = 0  # runs in the file
        self._next = 0.0  # time.monotonic() before which no rewrite is due

    def add(self, run) -> None:
        """Keep ``run`` (finished), and rewrite the file if a rewrite is due."""
        self.runs.append(run)
        if self.path is not None and time.monotonic() >= self._next:
            self.write()

    def write(self) -> None:
        """Rewrite the file with every run kept (no file, or no run kept: nothing)."""
        if self.path is None or not self.runs:
            return
        started = time.monotonic()
        with sigint.held():  # the count changes with the file, a press or not
            rewrite(self.path, self.record(self.runs, self.total))
            self.written = len(self.runs)
        done = time.monotonic()
        self._next = done + REWRITE_EVERY * (done - started)

    @contextmanager
    def reporting(self, command: str, noun: str) -> Iterator["RunsFile"]:
        """The command's loop over its runs: the file written whole when it ends, and on a
        Ctrl-C written too (further presses ignored) and reported in one line, e.g.
        ``sqp-formation: run interrupted; 2 of 5 seeds finished, in r.json``, raised on
        as ``ReportedInterrupt`` (the command line then ends with 130). Without a file a
        Ctrl-C passes as it is."""
        try:
            yield self
            self.write()  # every run, before anything after the loop can be interrupted
        except KeyboardInterrupt:
            if self.path is None or isinstance(sys.exc_info()[1], ReportedInterrupt):
                raise
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            self.write()
            where = f"in {self.path}" if self.written else f"{self.path} not written"
            interrupted(
                f"sqp-formation: {command} interrupted; "
                f"{self.written} of {self.total} {noun} finished, {where}"
            )
            raise ReportedInterrupt from None

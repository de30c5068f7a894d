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
from pathlib import Path

import numpy as np

from sims.interrupts import interrupted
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

    A path through ``/dev`` or ``/proc`` (``/dev/stdout``) is appended to, after this
    process's own output is flushed: opened to be written anew, ``/dev/stdout`` sent to a
    file by the shell would truncate that file and lose what the command printed."""
    text = dumps(data, indent) + "\n"
    try:
        if _special(path) is not False:
            sys.stdout.flush()
            with open(path, "a") as out:
                out.write(text)
        else:
            Path(path).write_text(text)
    except OSError as err:
        raise OSError(err.errno, err.strerror, str(path)) from None


_SPECIAL = ("/dev/", "/proc/")
"""Where a path names a device or a process's file (``/dev/stdout``, ``/proc/self/fd/1``),
not a directory entry that a rename may replace or an open may truncate."""


def _special(path: Path) -> bool | None:
    """Whether ``path``, or a link on the way to what it names, is under ``/dev`` or
    ``/proc`` (None: more than 40 links, the kernel's own limit)."""
    current = os.path.abspath(path)
    for _ in range(40):
        if current.startswith(_SPECIAL):
            return True
        if not os.path.islink(current):
            return False
        target = os.readlink(current)
        current = os.path.abspath(os.path.join(os.path.dirname(current), target))
    return None


def rewritable(path: Path) -> bool:
    """Whether ``path`` can be rewritten by ``rewrite``: it is missing or a regular file,
    reached through links none of which passes through ``/dev`` or ``/proc``. Not
    ``/dev/stdout``, even when the shell sent it to a file: renaming over the file it
    resolves to would leave the shell's file deleted and the output lost."""
    if _special(path) is not False:
        return False
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except FileNotFoundError:
        return True


def rewrite(path: Path, data, indent: int | None = 2) -> None:
    """``write`` to a file beside ``path`` (of this process's own name), then renamed over
    it, with Ctrl-C held (``sqp_formation.sigint.held``): a file rewritten as results come
    in is always one whole document, the old or the new, even if the process is killed
    meanwhile (the rename is atomic), and a press raises ``KeyboardInterrupt`` once it is
    done. The file keeps its permissions; ``path`` must be ``rewritable``."""
    path = Path(os.path.realpath(path))  # a link keeps pointing at the file
    partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
    with sigint.held():
        try:
            write(partial, data, indent)
            if path.exists():
                os.chmod(partial, stat.S_IMODE(path.stat().st_mode))
            os.replace(partial, path)
        except OSError as err:
            partial.unlink(missing_ok=True)
            raise OSError(err.errno, err.strerror, str(path)) from None


REWRITE_EVERY = 10
"""``RunsFile`` spends at most about 1 / ``REWRITE_EVERY`` of a command's time rewriting its
file: after a rewrite that took t seconds, the next waits at least ``REWRITE_EVERY`` t."""


class RunsFile:
    """The JSON file of a command whose runs finish one by one (``run --seeds``,
    ``faults``), rewritten (``rewrite``) as they finish, so that a Ctrl-C or a kill keeps
    the runs finished: after the first run, then no more often than ``REWRITE_EVERY`` asks,
    and in whole by ``write`` (at the end) and ``interrupted``.

    Parameters
    ----------
    path : the file (``rewritable``)
    total : how many runs the command will make
    record : the document of the runs finished: ``record(runs, total)``, a dict that marks
        itself partial when ``len(runs) < total``
    """

    def __init__(self, path: Path, total: int, record):
        self.path, self.total, self.record = path, total, record
        self.runs: list = []
        self.written = 0  # runs in the file
        self._next = 0.0  # time.monotonic() before which no rewrite is due

    def add(self, run) -> None:
        """Keep ``run`` (finished), and rewrite the file if a rewrite is due."""
        self.runs.append(run)
        if time.monotonic() >= self._next:
            self.write()

    def write(self) -> None:
        """Rewrite the file with every run kept (none kept: nothing to write)."""
        if not self.runs:
            return
        started = time.monotonic()
        with sigint.held():  # the count changes with the file, a press or not
            rewrite(self.path, self.record(self.runs, self.total))
            self.written = len(self.runs)
        done = time.monotonic()
        self._next = done + REWRITE_EVERY * (done - started)

    def interrupted(self, command: str, noun: str) -> int:
        """After a Ctrl-C: ignore further presses (``sims.interrupts.interrupted``), write
        every run kept and say how many, e.g. ``sqp-formation: run interrupted; 2 of 5
        seeds finished, in r.json``; returns 130."""
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        self.write()
        where = f"in {self.path}" if self.written else f"{self.path} not written"
        return interrupted(
            f"sqp-formation: {command} interrupted; "
            f"{self.written} of {self.total} {noun} finished, {where}"
        )

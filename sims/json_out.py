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
import stat
from pathlib import Path

import numpy as np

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
    write names ``path`` (a full disk reports no file name of its own)."""
    text = dumps(data, indent) + "\n"
    try:
        Path(path).write_text(text)
    except OSError as err:
        raise OSError(err.errno, err.strerror, str(path)) from None


def rewritable(path: Path) -> bool:
    """Whether ``path`` can be written again and again, each time one whole document: it
    is missing or a regular file (a link is followed), not a pipe such as ``/dev/stdout``
    read by another program."""
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except FileNotFoundError:
        return True


def rewrite(path: Path, data, indent: int | None = 2) -> None:
    """``write`` to a file beside ``path``, then renamed over it, with Ctrl-C held
    (``sqp_formation.sigint.held``): a file rewritten as results come in is always one
    whole document, the old or the new, even if the process is killed meanwhile (the
    rename is atomic), and a press raises ``KeyboardInterrupt`` once it is done."""
    path = Path(os.path.realpath(path))  # a link keeps pointing at the file
    partial = path.with_name(f".{path.name}.partial")
    with sigint.held():
        write(partial, data, indent)
        try:
            os.replace(partial, path)
        except OSError as err:
            raise OSError(err.errno, err.strerror, str(path)) from None

"""Output directories a command writes into, checked before anything runs, and what keeps
a path from being made; the command-line types of output paths."""

import argparse
import os
from pathlib import Path

from sqp_formation.errors import ConfigError


def file_in_the_way(path: Path) -> Path | None:
    """The nearest of ``path``'s parents that exists and is a file (so nothing can be made
    below it), or None."""
    return next((p for p in path.parents if p.exists() and not p.is_dir()), None)


def check_output_dir(option: str, path: Path) -> None:
    """Make the directory ``path`` that a command writes into, before anything runs.

    A report written after a long sweep must not fail on a typo in its path: a path
    through a file, or one the OS refuses to make, is a ``ConfigError`` naming ``option``.

    Parameters
    ----------
    option : the command-line option that names the directory
    path : the directory (made with its parents if missing)
    """
    blocker = path if path.exists() and not path.is_dir() else file_in_the_way(path)
    if blocker is not None:
        raise ConfigError(option, f"{blocker} is a file, not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(option, f"{path}: cannot be made ({err.strerror or err})") from None


def output_file(text: str) -> Path:
    """``type=`` of an option that names a file a command writes, e.g. ``--json``.

    ``Path`` would read ``''`` as ``.`` and drop a final ``/`` (``x.json/`` as
    ``x.json``): a text whose last part is empty, ``.`` or ``..`` names no file and is
    refused with ``argparse.ArgumentTypeError``, which argparse reports naming the option.
    """
    if os.path.basename(text) in ("", ".", ".."):
        shown = "an empty name" if not text else f"{text!r} (names a directory)"
        raise argparse.ArgumentTypeError(f"needs a file name, got {shown}")
    return Path(text)


def output_dir(text: str) -> Path:
    """``type=`` of an option that names a directory a command writes into, e.g.
    ``--out``: an empty text (which ``Path`` reads as ``.``) is refused as in
    ``output_file``; give ``.`` for the current directory."""
    if not text:
        raise argparse.ArgumentTypeError("needs a directory, got an empty name (give . for here)")
    return Path(text)

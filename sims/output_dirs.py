"""Output directories a command writes into, checked before anything runs, and what keeps
a path from being made."""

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

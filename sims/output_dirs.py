"""Output directories a command writes into, checked before anything runs."""

from pathlib import Path

from sqp_formation.errors import ConfigError


def check_output_dir(option: str, path: Path) -> None:
    """Make the directory ``path`` that a command writes into, before anything runs.

    A report written after a long sweep must not fail on a typo in its path: a path
    through a file, or one the OS refuses to make, is a ``ConfigError`` naming ``option``.

    Parameters
    ----------
    option : the command-line option that names the directory
    path : the directory (made with its parents if missing)
    """
    for place in (path, *path.parents):
        if place.exists() and not place.is_dir():
            raise ConfigError(option, f"{place} is a file, not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(option, f"{path}: cannot be made ({err.strerror or err})") from None

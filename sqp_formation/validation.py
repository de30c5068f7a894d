"""Small checks shared by the configuration dataclasses and the scenario loader."""

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sqp_formation.errors import ConfigError


def all_finite(values: np.ndarray) -> bool:
    """Whether every entry of the float array ``values`` is finite: ``np.isfinite(values)
    .all()`` without the reduction's overhead (hot paths, small arrays)."""
    return np.count_nonzero(np.isfinite(values)) == values.size


def finite_number(field: str, value) -> float:
    """Return ``value`` as a finite float, or raise ConfigError naming ``field``.

    Booleans are rejected (``True`` is not a number here).
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(field, f"expected a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(field, f"must be finite, got {value!r}")
    return value


def positive(field: str, value, allow_zero: bool = False) -> float:
    """Return ``value`` as a float > 0 (>= 0 with ``allow_zero``), or raise ConfigError
    naming ``field``."""
    value = finite_number(field, value)
    if value < 0.0 or (value == 0.0 and not allow_zero):
        bound = "non-negative" if allow_zero else "positive"
        raise ConfigError(field, f"must be {bound}, got {value!r}")
    return value


def integer(field: str, value, minimum: int | None = None, maximum: int | None = None) -> int:
    """Return ``value`` as an int (not a bool), within ``minimum`` and ``maximum`` when
    given, or raise ConfigError naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(field, f"expected an integer, got {type(value).__name__} {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(field, f"must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ConfigError(field, f"must be <= {maximum}, got {value}")
    return int(value)


def vector(field: str, value, length: int, nonneg: bool = False) -> tuple[float, ...]:
    """Return ``value``, a sequence of ``length`` finite numbers (each >= 0 with ``nonneg``),
    as a tuple of floats, or raise ConfigError naming ``field`` (or ``field[i]``)."""
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ConfigError(field, f"expected a list of {length} numbers, got {value!r}")
    if len(value) != length:
        raise ConfigError(field, f"expected {length} numbers, got {len(value)}")
    out = tuple(finite_number(f"{field}[{i}]", v) for i, v in enumerate(value))
    if nonneg and any(v < 0 for v in out):
        raise ConfigError(field, f"entries must be non-negative, got {list(out)}")
    return out


def choice(field: str, value, options: Sequence[str]) -> str:
    """Return ``value`` if it is one of ``options``, or raise ConfigError naming ``field``
    and listing the options."""
    if value not in options:
        raise ConfigError(field, f"must be one of {', '.join(map(repr, options))}, got {value!r}")
    return value


def read_text(field: str, path: Path) -> str:
    """The UTF-8 text of the input file ``path``, or a ConfigError naming ``field`` when it
    is not UTF-8 (a binary or a Latin-1 file given by mistake) or cannot be read."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(
            field, f"{path}: not UTF-8 text (byte {err.start}: {err.object[err.start]:#04x})"
        ) from None
    except OSError as err:  # unreadable: permissions, a device, a file gone meanwhile
        raise ConfigError(field, f"cannot read {path}: {err.strerror or err}") from None

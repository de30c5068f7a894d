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


def _python(value):
    """numpy's integer and float scalars as Python's (``np.bool_`` is neither: refused as a
    bool is); anything else unchanged."""
    return value.item() if isinstance(value, np.integer | np.floating) else value


def finite_number(field: str, value) -> float:
    """Return ``value`` (Python's or numpy's integer or float) as a finite float, or raise
    ConfigError naming ``field``.

    Booleans are rejected (``True`` is not a number here).
    """
    value = _python(value)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(field, f"expected a number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(field, f"must be finite, got {value!r}")
    return value


def positive(
    field: str, value, allow_zero: bool = False, maximum: float | None = None, why: str = ""
) -> float:
    """Return ``value`` as a float > 0 (>= 0 with ``allow_zero``) and, when ``maximum`` is
    given, at most ``maximum`` (``at_most``, saying ``why``), or raise ConfigError naming
    ``field``."""
    value = finite_number(field, value)
    if value < 0.0 or (value == 0.0 and not allow_zero):
        bound = "non-negative" if allow_zero else "positive"
        raise ConfigError(field, f"must be {bound}, got {value!r}")
    if maximum is not None:
        at_most(field, value, maximum, why)
    return value


def at_most(field: str, value: float, bound: float, why: str) -> float:
    """Return ``value`` if it is at most ``bound``, else raise ConfigError naming ``field``
    and saying ``why`` (e.g. ``"config.MAX_WEIGHT"``)."""
    if value > bound:
        raise ConfigError(field, f"must be <= {bound:g} ({why}), got {value!r}")
    return value


def integer(field: str, value, minimum: int | None = None, maximum: int | None = None) -> int:
    """Return ``value`` (Python's or numpy's integer, not a bool) as an int, within
    ``minimum`` and ``maximum`` when given, or raise ConfigError naming ``field``."""
    value = _python(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(field, f"expected an integer, got {type(value).__name__} {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(field, f"must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ConfigError(field, f"must be <= {maximum}, got {value}")
    return int(value)


def vector(
    field: str,
    value,
    length: int,
    nonneg: bool = False,
    maximum: float | None = None,
    why: str = "",
) -> tuple[float, ...]:
    """Return ``value``, a sequence or 1-D numpy array of ``length`` finite real numbers
    (Python's or numpy's; each >= 0 with ``nonneg``, each at most ``maximum`` when given,
    saying ``why``), as a tuple of floats, or raise ConfigError naming ``field`` (or
    ``field[i]``)."""
    if isinstance(value, np.ndarray) and value.ndim == 1:
        value = list(value)  # numpy scalars, checked one by one below
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ConfigError(field, f"expected a list of {length} numbers, got {shown(value)}")
    if len(value) != length:
        raise ConfigError(field, f"expected {length} numbers, got {len(value)}")
    out = tuple(finite_number(f"{field}[{i}]", v) for i, v in enumerate(value))
    if nonneg and any(v < 0 for v in out):
        raise ConfigError(field, f"entries must be non-negative, got {list(out)}")
    if maximum is not None:
        for i, v in enumerate(out):
            at_most(f"{field}[{i}]", v, maximum, why)
    return out


def shown(value, width: int = 80) -> str:
    """The repr of ``value`` on one line (a numpy array's repr spans lines), at most
    ``width`` characters, for an error message."""
    text = " ".join(repr(value).split())
    return text if len(text) <= width else text[: width - 3] + "..."


def real_array(value) -> np.ndarray | None:
    """``value`` as a numpy array of an integer or float dtype, or None when it holds
    anything else: a bool, a complex number, a string or another object is refused, never
    converted (numpy turns ``True`` into 1, ``"1"`` into 1.0 and drops an imaginary part).

    A float64 array is returned as it is (no copy).
    """
    if isinstance(value, np.ndarray):
        return value if value.dtype.kind in "iuf" else None
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):  # ragged nesting
        return None
    if array.dtype.kind not in "iuf" or (array.ndim and _holds_bool(value)):
        return None
    return array


_BOOLS = (bool, np.bool_)
_NESTED = (list, tuple, np.ndarray)


def _holds_bool(values) -> bool:
    """Whether the (nested) list or tuple ``values`` holds a bool, which numpy would have
    promoted to the integer or float dtype of its neighbours."""
    for v in values:
        if isinstance(v, _BOOLS):
            return True
        if isinstance(v, _NESTED) and (
            v.dtype.kind == "b" if isinstance(v, np.ndarray) else _holds_bool(v)
        ):
            return True
    return False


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

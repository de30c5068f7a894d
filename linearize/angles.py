"""Angle helpers."""

import math

import numpy as np


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to the half-open interval (-pi, pi].

    Parameters
    ----------
    angle : array_like or float
        Angles in radians, any shape.

    Returns
    -------
    Same shape as ``angle``, each value in (-pi, pi].
    """
    wrapped = np.pi - np.mod(np.pi - np.asarray(angle, dtype=float), 2.0 * np.pi)
    if np.ndim(wrapped) == 0:
        return float(wrapped)
    return wrapped


# 0-d float64 arrays: numpy converts a Python float operand on every call, these it does not
_PI = np.array(np.pi)
_TWO_PI = np.array(2.0 * np.pi)


def wrap_array(angle: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``wrap_angle`` for a float64 ndarray, without the scalar handling (hot paths).

    The same formula, bit for bit, computed in one buffer: a new array, or ``out`` (which
    may be ``angle`` itself, to wrap in place).
    """
    out = np.subtract(_PI, angle, out=out)
    np.mod(out, _TWO_PI, out=out)
    return np.subtract(_PI, out, out=out)


def wrap_float(angle: float) -> float:
    """``wrap_angle`` for one Python float ``angle`` (rad; hot paths): the same formula.

    Python's float ``%`` and ``np.mod`` both take fmod and move the result to the
    divisor's sign, so this equals ``wrap_angle(angle)`` exactly, without numpy's
    per-call overhead.
    """
    return math.pi - (math.pi - angle) % (2.0 * math.pi)

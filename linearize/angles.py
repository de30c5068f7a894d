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


def wrap_array(angle: np.ndarray) -> np.ndarray:
    """``wrap_angle`` for an ndarray, without the scalar handling (hot paths)."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


def wrap_float(angle: float) -> float:
    """``wrap_angle`` for one Python float (hot paths): the same formula, bit for bit.

    Python's float ``%`` and ``np.mod`` both take fmod and move the result to the
    divisor's sign, so this equals ``wrap_angle(angle)`` exactly, without numpy's
    per-call overhead.
    """
    return math.pi - (math.pi - angle) % (2.0 * math.pi)

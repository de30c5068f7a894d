"""Convex inner approximations of circular keep-out zones as half-planes."""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HalfPlanes:
    """Constraints normal . p >= offset, for a batch.

    Shapes: normal (..., 2) unit vectors, offset (...).
    """

    normal: np.ndarray
    offset: np.ndarray


def circle_halfplanes(
    points: np.ndarray,
    centres: np.ndarray,
    radius: np.ndarray | float,
    fallback_direction: np.ndarray | None = None,
) -> HalfPlanes:
    """Half-planes tangent to circles, oriented from the linearisation points (eq. 4.11a).

    The keep-out constraint ``||p - c|| >= r`` is replaced by its linearisation at p_bar,
    ``a . p >= a . c + r`` with ``a = (p_bar - c) / ||p_bar - c||``: the half-plane tangent
    to the circle at the point facing p_bar. Any p in it is outside the circle, so the
    approximation is conservative, and it is exact at first order at p_bar.

    Parameters
    ----------
    points : (..., 2) linearisation positions p_bar (m)
    centres : (..., 2) circle centres c (m), broadcastable against ``points``
    radius : float or (...) keep-out radius r (m)
    fallback_direction : (..., 2), optional
        Normal used where p_bar coincides with c (the direction is then undefined);
        defaults to +x.

    Returns
    -------
    HalfPlanes with the broadcast leading shape.
    """
    centres = np.asarray(centres, dtype=float)
    diff = np.asarray(points, dtype=float) - centres
    dist = np.hypot(diff[..., 0], diff[..., 1])
    degenerate = dist < 1e-9
    normal = diff / np.maximum(dist, 1e-9)[..., None]
    if degenerate.any():
        fb = np.array([1.0, 0.0]) if fallback_direction is None else fallback_direction
        fb = np.broadcast_to(np.asarray(fb, dtype=float), normal.shape)
        fb = fb / np.maximum(np.linalg.norm(fb, axis=-1, keepdims=True), 1e-12)
        normal = np.where(degenerate[..., None], fb, normal)
    offset = normal[..., 0] * centres[..., 0] + normal[..., 1] * centres[..., 1] + radius
    return HalfPlanes(normal=normal, offset=offset)

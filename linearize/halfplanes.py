"""Convex inner approximations of circular keep-out zones as half-planes."""

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from linearize.records import fast_init

CONFLICT = 1.5
"""Two shared plans closer than CONFLICT * r_safety at a step are in conflict (crossing).

Below 2 r_safety but above this the bisector still separates them sensibly; the margin
keeps solver tolerance (plans a few mm inside 2 r_safety) from counting as a conflict."""


@fast_init
@dataclass(frozen=True)
class HalfPlanes:
    """Constraints normal . p >= offset, for a batch.

    Attributes
    ----------
    normal : (..., 2) unit normals
    offset : (...) offsets (m)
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
    if dist.size and dist.flat[dist.argmin()] >= 1e-9:  # dist.min(), without its overhead
        normal = diff / dist[..., None]  # the common case: no point on a centre
    else:
        degenerate = dist < 1e-9
        normal = diff / np.maximum(dist, 1e-9)[..., None]
        if degenerate.any():
            fb = np.array([1.0, 0.0]) if fallback_direction is None else fallback_direction
            fb = np.broadcast_to(np.asarray(fb, dtype=float), normal.shape)
            fb = fb / np.maximum(np.linalg.norm(fb, axis=-1, keepdims=True), 1e-12)
            normal = np.where(degenerate[..., None], fb, normal)
    products = normal * centres  # the dot product normal . centre, term by term
    offset = products[..., 0] + products[..., 1] + radius
    return HalfPlanes(normal=normal, offset=offset)


def buffered_halfplanes(
    mine: np.ndarray,
    theirs: np.ndarray,
    keep_out: float,
    tie_break: np.ndarray,
    propagate: bool = False,
    mine_first: np.ndarray | None = None,
    bias: float = 0.0,
) -> HalfPlanes:
    """My half of the buffered split between two shared plans (reciprocal avoidance).

    Both robots of a pair call this with the same two shared plans, swapped. Each gets a
    half-plane a . p >= b on its side of one common separating line, keep_out (r_safety)
    away from it, so when both satisfy theirs they are at least 2 keep_out apart. The
    partner's normal and offset are exact negatives of mine (IEEE subtraction, addition
    and negation are exactly antisymmetric), so the guarantee survives rounding.

    The line is the perpendicular bisector of the two plans' positions, a = (mine - theirs)
    normalised. Where the plans already conflict (closer than 2 keep_out: they would have
    to cross) the direction between them says little, so with ``propagate`` the normal
    of the last earlier step without conflict is kept, and with ``mine_first`` the line
    moves from the mid-point to keep_out from the robot that goes first, which keeps its
    plan while the other yields.

    Parameters
    ----------
    mine, theirs : (K, N, 2) the two robots' shared positions at the same N times (m)
    keep_out : r_safety (m)
    tie_break : (K, N, 2) or broadcastable, unit normals used where the two positions
        coincide; the partner must pass the negated vector
    propagate : keep the last conflict-free normal along the horizon (axis 1)
    mine_first : (K,) bool, I go first in a conflict with neighbour k (the partner must
        pass the negation); None keeps the mid-point
    bias : rotate the separating line by this angle (rad, counter-clockwise, the same for
        both robots): each robot of a pair is nudged to pass the other on its right
    """
    mine = np.asarray(mine, dtype=float)
    theirs = np.asarray(theirs, dtype=float)
    diff = mine - theirs
    dist = np.hypot(diff[..., 0], diff[..., 1])
    normal = diff / np.maximum(dist, _TINY)[..., None]
    same = dist < _TINY
    if np.count_nonzero(same):  # ndarray.any, without the reduction's overhead
        normal = np.where(same[..., None], np.broadcast_to(tie_break, normal.shape), normal)
    anchor = mine + theirs
    anchor *= _HALF
    if propagate:
        ok = dist >= CONFLICT * keep_out
        ok[..., 0] = True
    if propagate and np.count_nonzero(ok) < ok.size:
        normal, anchor = _keep_clear_normals(mine, theirs, keep_out, normal, anchor, ok, mine_first)
    if bias:
        normal = _rotated(normal, _rotation(float(bias)))
    offset = normal[..., 0] * anchor[..., 0]
    offset += normal[..., 1] * anchor[..., 1]
    offset += keep_out
    return HalfPlanes(normal=normal, offset=offset)


# 0-d float64 constants: numpy converts a Python float operand on every call, these it does not
_TINY = np.array(1e-12)
_HALF = np.array(0.5)


def _keep_clear_normals(mine, theirs, keep_out, normal, anchor, ok, mine_first):
    """``buffered_halfplanes``' conflicts: where the plans cross (``~ok`` and on the other
    side of the last clear normal), that normal (K, N, 2) and, with ``mine_first``, the line
    keep_out from the robot that goes first (the anchor (K, N, 2), m)."""
    last = np.maximum.accumulate(np.where(ok, np.arange(ok.shape[-1]), 0), axis=-1)
    kept = np.take_along_axis(normal, last[..., None], axis=-2)
    # a conflict is a crossing: close, and on the other side of the last clear normal
    crossing = ~ok & (np.einsum("...i,...i->...", normal, kept) < 0.0)
    normal = np.where(crossing[..., None], kept, normal)
    if mine_first is not None:
        first = np.asarray(mine_first, dtype=bool)[:, None, None]
        lead = np.where(first, mine - keep_out * normal, theirs + keep_out * normal)
        anchor = np.where(crossing[..., None], lead, anchor)
    return normal, anchor


@lru_cache(maxsize=16)
def _rotation(angle: float) -> np.ndarray:
    """(2, 2) rows (c, s) and (-s, c), c = cos(``angle``), s = sin(``angle``) (rad): a
    vector's x and y parts of its rotation counter-clockwise by ``angle`` (read-only)."""
    c, s = np.cos(angle), np.sin(angle)
    rotation = np.array([[c, s], [-s, c]])
    rotation.setflags(write=False)
    return rotation


def _rotated(normal: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``normal`` (..., 2) rotated by ``rotation`` (``_rotation``): (c x - s y, s x + c y),
    each sum of the two products (a new array)."""
    terms = normal[..., :, None] * rotation  # (..., 2, 2): the x and the y parts
    return np.add(terms[..., 0, :], terms[..., 1, :])

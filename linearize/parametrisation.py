"""The controller's internal input parametrisation for the polar model.

The thesis's input u = [v, phi, omega] (eq. 4.3) makes the dynamics nonlinear and singular
at v = 0. The convex controller instead uses the world-frame velocity
w = [a, b, omega] = [v cos(theta + phi), v sin(theta + phi), omega]: with it eq. 4.5 is
*linear*, q+ = q + dt w, at rest too. The nonlinearity moves into the costs on phi and on
Delta v, Delta phi (eqs. 4.6, 4.9), which ``linearize.gauss_newton`` linearises, and into
the speed bound ||(a, b)|| <= v_max, which ``speed_polygon`` linearises.
"""

from functools import lru_cache

import numpy as np

from linearize.angles import wrap_array


def to_world_velocity(heading: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Polar input ``u`` (..., 3) at ``heading`` (...,) -> world velocity input w (..., 3).

    Parameters
    ----------
    heading : (...,) headings theta (rad)
    u : (..., 3) polar inputs [v, phi, omega] (m/s, rad, rad/s)
    """
    u = np.asarray(u, dtype=float)
    direction = np.asarray(heading) + u[..., 1]
    return np.stack(
        [u[..., 0] * np.cos(direction), u[..., 0] * np.sin(direction), u[..., 2]], axis=-1
    )


def to_polar(heading: np.ndarray, w: np.ndarray, phi_at_rest: np.ndarray | float = 0.0):
    """World velocity input ``w`` (..., 3) at ``heading`` (...,) -> polar input (..., 3).

    Parameters
    ----------
    heading : (...,) headings theta (rad)
    w : (..., 3) world velocity inputs [a, b, omega] (m/s, m/s, rad/s)
    phi_at_rest : phi (rad) returned where the speed is below 1e-9 m/s and the direction
        is undefined
    """
    w = np.asarray(w, dtype=float)
    out = np.empty(w.shape)
    speed = np.hypot(w[..., 0], w[..., 1], out=out[..., 0])
    phi = np.arctan2(w[..., 1], w[..., 0], out=out[..., 1])
    phi -= heading
    wrap_array(phi, out=phi)
    # speed.min() (NaN first, as ndarray.min) without its overhead; else no input is at
    # rest (nor NaN)
    if speed.size and not speed.flat[speed.argmin()] > 1e-9:
        out[..., 1] = np.where(speed <= 1e-9, phi_at_rest, phi)
    out[..., 2] = w[..., 2]
    return out


def speed_polygon(direction: np.ndarray, v_max: float, sides: int = 8, outer: bool = False):
    """Polygon approximating the speed disk ||(a, b)|| <= v_max, aligned with ``direction``.

    ``outer=False``: inscribed, with a corner on the linearisation direction e. Always
    feasible (the plan never exceeds v_max) and the full speed stays available along e; off
    it the loss is at most 1 - cos(pi / sides) (7.6 % for 8 sides). The corner locks the
    direction of a robot at full speed, so an SQP iterated to convergence can stop short of
    the true optimum.

    ``outer=True``: circumscribed, with a facet centred on e: e . w <= v_max is exactly the
    first-order linearisation of ||w|| <= v_max at a velocity along e, so a converged SQP
    meets the true bound's optimality conditions; between facet centres the speed may exceed
    v_max by at most 1 / cos(pi / sides) - 1 (8.2 %), which the controller clips. Its first
    normal is e itself.

    Parameters
    ----------
    direction : (N,) angle psi (rad) of the linearisation velocity per stage, or (N, 2)
        unit vectors
    v_max : the speed disk's radius (m/s)
    sides : even number of polygon sides
    outer : circumscribed (True) or inscribed (False), as above

    Returns
    -------
    normals : (N, sides/2, 2) unit normals of opposite facet pairs
    bound : float, each pair is -bound <= normal . (a, b) <= bound
    """
    direction = np.asarray(direction, dtype=float)
    if direction.ndim == 1:  # angles -> unit vectors
        direction = np.stack([np.cos(direction), np.sin(direction)], axis=-1)
    rotations, shrink = _facet_rotations(sides, outer)
    # normal_j = (x c_j - y s_j, x s_j + y c_j) = x (c_j, s_j) + y (-s_j, c_j)
    terms = direction[:, :, None] * rotations  # (N, 2, sides): the x and the y parts
    normals = np.add(terms[:, 0], terms[:, 1]).reshape(direction.shape[0], sides // 2, 2)
    return normals, float(v_max) if outer else v_max * shrink


@lru_cache(maxsize=16)
def _facet_rotations(sides: int, outer: bool) -> tuple[np.ndarray, float]:
    """The rows (c_j, s_j) and (-s_j, c_j), j = 0..sides/2 - 1, side by side (2, sides),
    read-only, of the facet normals' angles to the direction; and cos(pi / sides), the
    inscribed polygon's inner radius over v_max.

    The angles are j 2 pi / sides, plus pi / sides when inscribed.
    """
    angles = (0.0 if outer else np.pi / sides) + np.arange(sides // 2) * (2 * np.pi / sides)
    c, s = np.cos(angles), np.sin(angles)
    rotations = np.stack([np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)])
    rotations = rotations.reshape(2, sides)
    rotations.setflags(write=False)
    return rotations, np.cos(np.pi / sides)

"""Gauss–Newton terms: a weighted squared residual, linearised at a point.

A term w * r(z)^2 with r(z) ~= r_bar + J (z - z_bar) = J z + d contributes the convex
quadratic w (J z + d)^2, i.e. Hessian 2 w J J' and gradient 2 w d J in the variables it
touches. Its gradient equals the exact term's gradient at z_bar, and its value is exact
there.

The residuals here are those of the polar model's input costs written in the world-velocity
parametrisation (see ``linearize.parametrisation``): phi = psi(a, b) - theta with
psi = atan2(b, a), and v = ||(a, b)||.
"""

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from linearize.angles import wrap_array, wrap_float


@dataclass(frozen=True)
class GaussNewtonTerms:
    """R residuals r_i ~= J_i . z_i + d_i with weights w_i, each over k variables.

    Shapes: jacobian (R, k), constant (R,), weight (R,).
    """

    jacobian: np.ndarray
    constant: np.ndarray
    weight: np.ndarray

    def hessian(self) -> np.ndarray:
        """(R, k, k) blocks 2 w J J'."""
        J = self.jacobian
        return 2.0 * self.weight[:, None, None] * J[:, :, None] * J[:, None, :]

    def gradient(self) -> np.ndarray:
        """(R, k) blocks 2 w d J."""
        return 2.0 * (self.weight * self.constant)[:, None] * self.jacobian

    def value(self, z: np.ndarray) -> np.ndarray:
        """(R,) linearised residuals at z (R, k)."""
        return np.einsum("rk,rk->r", self.jacobian, z) + self.constant


def velocity_directions(w: np.ndarray, heading: np.ndarray, initial_phi: float, speed_floor: float):
    """Unit direction (N, 2) and linearisation speed (N,) of world velocities w (N, >=2).

    Below ``speed_floor`` the direction of motion is undefined; there the robot keeps the
    phi (direction relative to its heading, ``heading`` (N,) rad) of the previous stage —
    ``initial_phi`` before stage 0 — as a robot that slows down keeps its phi while it may
    turn. The speed used to scale direction changes is at least ``speed_floor``.
    """
    speed = np.hypot(w[:, 0], w[:, 1])
    threshold = max(speed_floor, 1e-9)
    if speed.min() >= threshold:
        # every stage fast (the common case): then max(speed, 1e-9) and
        # max(speed, speed_floor) are the speed itself
        return w[:, :2] / speed[:, None], speed
    fast = speed >= threshold
    direction = w[:, :2] / np.maximum(speed, 1e-9)[:, None]
    phi = np.arctan2(direction[:, 1], direction[:, 0]) - heading
    source = np.maximum.accumulate(np.where(fast, np.arange(fast.size), -1))
    held = np.where(source >= 0, phi[np.maximum(source, 0)], initial_phi)
    psi = heading + held
    slow = ~fast
    direction[slow, 0] = np.cos(psi[slow])
    direction[slow, 1] = np.sin(psi[slow])
    return direction, np.maximum(speed, speed_floor)


def polar_input_terms(
    w_bar: np.ndarray,
    theta_bar: np.ndarray,
    direction: np.ndarray,
    speed_lin: np.ndarray,
    last_speed: float,
    last_phi: float | None,
    phi_weight: float,
    dv_weight: float,
    dphi_weight: float,
) -> dict[str, GaussNewtonTerms]:
    """Gauss–Newton terms of R_phi phi^2 (eq. 4.6) and R_eff on Delta v, Delta phi (4.9).

    Parameters
    ----------
    w_bar : (N, 3) linearisation inputs [a, b, omega]; theta_bar : (N,) headings theta_n
    direction, speed_lin : from ``velocity_directions``
    last_speed, last_phi : the applied input before this step (Delta u_0); ``last_phi``
        None when it is undefined (the robot was at rest), which drops Delta phi_0

    Returns
    -------
    dict with
    ``"phi"``: variables (a_n, b_n, theta_n), residual phi_n;
    ``"dv"``: variables (a_n, b_n, a_{n-1}, b_{n-1}), residual v_n - v_{n-1};
    ``"dphi"``: variables (a_n, b_n, theta_n, a_{n-1}, b_{n-1}, theta_{n-1}), residual
    phi_n - phi_{n-1}. Row 0 of "dv" and "dphi" is against the last applied input; its
    "previous" variables get a zero Jacobian.
    """
    N = w_bar.shape[0]
    ex, ey = direction[:, 0], direction[:, 1]
    a, b = w_bar[:, 0], w_bar[:, 1]
    inv = 1.0 / speed_lin
    # one buffer for the three Jacobians, [J_phi | J_dv | J_dphi]; the terms are views
    J = np.zeros((N, 13))
    J_phi, J_dv, J_dphi = J[:, :3], J[:, 3:7], J[:, 7:]
    # d phi / d(a, b, theta) = (-e_y / v, e_x / v, -1) at the linearisation point
    np.multiply(direction[:, ::-1], inv[:, None], out=J_phi[:, :2])
    np.negative(J_phi[:, 0], out=J_phi[:, 0])
    J_phi[:, 2] = -1.0
    phi_bar = wrap_array(np.arctan2(ey, ex) - theta_bar)
    jz = J_phi[:, 0] * a + J_phi[:, 1] * b - theta_bar  # J_phi . z_bar
    terms = {"phi": GaussNewtonTerms(J_phi, phi_bar - jz, _constant(N, phi_weight))}
    # v ~= ||w_bar|| + e . (w - w_bar) = e . w + v_const
    v_const = np.hypot(a, b) - (ex * a + ey * b)
    J_dv[:, :2] = direction
    np.negative(direction[:-1], out=J_dv[1:, 2:])
    d_dv = np.empty(N)
    np.subtract(v_const[1:], v_const[:-1], out=d_dv[1:])
    d_dv[0] = v_const[0] - last_speed
    terms["dv"] = GaussNewtonTerms(J_dv, d_dv, _constant(N, dv_weight))
    # phi_n - phi_{n-1} ~= J_n z_n - J_{n-1} z_{n-1}
    #                      + wrap(phi_bar_n - phi_bar_{n-1}) - (J_n zb_n - J_{n-1} zb_{n-1})
    J_dphi[:, :3] = J_phi
    np.negative(J_phi[:-1], out=J_dphi[1:, 3:])
    d_dphi = np.empty(N)
    np.subtract(wrap_array(phi_bar[1:] - phi_bar[:-1]), jz[1:] - jz[:-1], out=d_dphi[1:])
    weights = _constant(N, dphi_weight)
    if last_phi is None:
        weights = weights.copy()
        d_dphi[0] = 0.0
        weights[0] = 0.0
    else:
        d_dphi[0] = wrap_float(float(phi_bar[0]) - last_phi) - float(jz[0])
    terms["dphi"] = GaussNewtonTerms(J_dphi, d_dphi, weights)
    return terms


@lru_cache(maxsize=128)
def _constant(n: int, value: float) -> np.ndarray:
    """A read-only (n,) array of ``value`` (weights repeat every step)."""
    out = np.full(n, value)
    out.setflags(write=False)
    return out

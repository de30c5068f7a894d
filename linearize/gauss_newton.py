"""Gauss–Newton terms: a weighted squared residual, linearised at a point.

A term w * r(z)^2 with r(z) ~= r_bar + J (z - z_bar) = J z + d contributes the convex
quadratic w (J z + d)^2, i.e. Hessian 2 w J J' and gradient 2 w d J in the variables it
touches. Its gradient equals the exact term's gradient at z_bar, and its value is exact
there.

The residuals here are those of the polar model's input costs written in the world-velocity
parametrisation (see ``linearize.parametrisation``): phi = psi(a, b) - theta with
psi = atan2(b, a), and v = ||(a, b)||.
"""

from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from linearize.angles import wrap_array, wrap_float
from linearize.records import fast_init

_MINUS_ONE = np.array(-1.0)  # 0-d: numpy converts a Python float operand on every call


@fast_init
@dataclass(frozen=True)
class GaussNewtonTerms:
    """R residuals r_i ~= J_i . z_i + d_i with weights w_i, each over k variables.

    Attributes
    ----------
    jacobian : (R, k) J, each row over its own k variables z_i
    constant : (R,) d
    weight : (R,) w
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
        """(R,) linearised residuals J_i . z_i + d_i at ``z`` (R, k)."""
        return np.einsum("rk,rk->r", self.jacobian, z) + self.constant


def velocity_directions(w: np.ndarray, heading: np.ndarray, initial_phi: float, speed_floor: float):
    """Unit direction (N, 2) and linearisation speed (N,) of world velocities ``w`` (N, >=2).

    Below ``speed_floor`` the direction of motion is undefined; there the robot keeps the
    phi (direction relative to its heading, ``heading`` (N,) rad) of the previous stage —
    ``initial_phi`` before stage 0 — as a robot that slows down keeps its phi while it may
    turn. The speed used to scale direction changes is at least ``speed_floor``.
    """
    speed = np.hypot(w[:, 0], w[:, 1])
    threshold = max(speed_floor, 1e-9)
    if speed[speed.argmin()] >= threshold:  # speed.min(), NaN first, without its overhead
        # every stage fast (the common case): then max(speed, 1e-9) and
        # max(speed, speed_floor) are the speed itself
        return w[:, :2] / speed[:, None], speed
    fast = speed >= threshold
    direction = w[:, :2] / np.maximum(speed, _FLOOR)[:, None]
    # [initial_phi, phi_0, ..., phi_{N-1}]: entry 1 + n is stage n's phi
    phis = np.empty(speed.size + 1)
    phis[0] = initial_phi
    np.subtract(np.arctan2(direction[:, 1], direction[:, 0]), heading, out=phis[1:])
    # per stage, 1 + the last fast stage up to it (0 for none: initial_phi)
    source = np.maximum.accumulate(np.where(fast, _stages(speed.size), 0))
    psi = heading + phis[source]
    slow = (~fast).nonzero()[0]
    direction[slow, 0] = np.cos(psi[slow])
    direction[slow, 1] = np.sin(psi[slow])
    return direction, np.maximum(speed, speed_floor)


_FLOOR = np.array(1e-9)  # 0-d: numpy converts a Python float operand on every call


@lru_cache(maxsize=16)
def _stages(n: int) -> np.ndarray:
    """(n,) read-only 1..n."""
    out = np.arange(1, n + 1)
    out.setflags(write=False)
    return out


POLAR_GROUPS = ("phi", "dv", "dphi")
"""Names of the polar robot's input Gauss–Newton groups, in the QP's order."""


@fast_init
@dataclass(frozen=True)
class PolarInputTerms:
    """The polar robot's phi, Delta v and Delta phi groups in factored form.

    Every Jacobian entry of the three groups is, up to its sign, one of four numbers of
    stage n or n-1, or 1, or 0: d phi / d(a, b) = g = (-e_y, e_x) / v,
    d phi / d theta = -1 and d v / d(a, b) = e, the unit direction of the linearisation
    velocity. The QP writes P and q from these factors directly
    (``MPCQuadraticProgram.write_gauss_newton``); ``groups`` expands them into the
    ``GaussNewtonTerms`` of each group (those ``polar_input_terms`` returns).

    Attributes
    ----------
    factors : (4, N) rows g_x, g_y, e_x, e_y
    constants : (3, N) residual constants d of the "phi", "dv" and "dphi" rows
    phi_weight, dv_weight, dphi_weight : the groups' weights (every row)
    first_dphi : whether row 0 of "dphi" (against the last applied phi) counts; its weight
        is zero otherwise
    """

    factors: np.ndarray
    constants: np.ndarray
    phi_weight: float
    dv_weight: float
    dphi_weight: float
    first_dphi: bool

    def groups(self) -> dict[str, GaussNewtonTerms]:
        """The three groups as ``GaussNewtonTerms``, over the variables listed in
        ``polar_input_factors``."""
        N = self.factors.shape[1]
        g, e = self.factors[:2].T, self.factors[2:].T
        J = np.zeros((N, 13))  # one buffer, [J_phi | J_dv | J_dphi]; the terms are views
        J_phi, J_dv, J_dphi = J[:, :3], J[:, 3:7], J[:, 7:]
        J_phi[:, :2] = g
        J_phi[:, 2] = -1.0
        J_dv[:, :2] = e
        np.negative(e[:-1], out=J_dv[1:, 2:])
        J_dphi[:, :3] = J_phi
        np.negative(J_phi[:-1], out=J_dphi[1:, 3:])
        weights = _constant(N, self.dphi_weight)
        if not self.first_dphi:
            weights = weights.copy()
            weights[0] = 0.0
        d_phi, d_dv, d_dphi = self.constants
        return {
            "phi": GaussNewtonTerms(J_phi, d_phi, _constant(N, self.phi_weight)),
            "dv": GaussNewtonTerms(J_dv, d_dv, _constant(N, self.dv_weight)),
            "dphi": GaussNewtonTerms(J_dphi, d_dphi, weights),
        }


def polar_input_factors(
    w_bar: np.ndarray,
    theta_bar: np.ndarray,
    direction: np.ndarray,
    speed_lin: np.ndarray,
    last_speed: float,
    last_phi: float | None,
    phi_weight: float,
    dv_weight: float,
    dphi_weight: float,
) -> PolarInputTerms:
    """Gauss–Newton terms of R_phi phi^2 (eq. 4.6) and R_eff on Delta v, Delta phi (4.9),
    in factored form (``polar_input_terms`` expands them).

    Parameters
    ----------
    w_bar : (N, 3) linearisation inputs [a, b, omega]
    theta_bar : (N,) linearisation headings theta_n (rad)
    direction, speed_lin : from ``velocity_directions``
    last_speed, last_phi : the applied input before this step (Delta u_0); ``last_phi``
        None when it is undefined (the robot was at rest), which drops Delta phi_0
    phi_weight, dv_weight, dphi_weight : R_phi and R_eff's v and phi weights

    The groups, expanded: ``"phi"``: variables (a_n, b_n, theta_n), residual phi_n;
    ``"dv"``: variables (a_n, b_n, a_{n-1}, b_{n-1}), residual v_n - v_{n-1};
    ``"dphi"``: variables (a_n, b_n, theta_n, a_{n-1}, b_{n-1}, theta_{n-1}), residual
    phi_n - phi_{n-1}. Row 0 of "dv" and "dphi" is against the last applied input; its
    "previous" variables get a zero Jacobian.

    The residual constants are those of the groups: phi_bar - J_phi . z_bar for "phi"
    (phi_bar = wrap(psi - theta_bar)), v_c,n - v_c,n-1 for "dv" with
    v_c = ||w_bar|| - e . w_bar (row 0: v_c,0 - last_speed), and
    wrap(phi_bar_n - phi_bar_n-1) - (J_phi,n . zb_n - J_phi,n-1 . zb_n-1) for "dphi"
    (row 0 against ``last_phi``; zero when it is None).
    """
    N = w_bar.shape[0]
    # rows e_x, e_y and a, b copied once: numpy's calls on small contiguous rows cost about
    # half those on strided columns
    factors = np.empty((4, N))
    factors[2:] = direction.T
    ex, ey = factors[2], factors[3]
    ab = w_bar[:, :2].T.copy()
    # d phi / d(a, b) = g = (-e_y / v, e_x / v) at the linearisation point
    minus_inv = _MINUS_ONE / speed_lin
    np.multiply(ey, minus_inv, out=factors[0])
    np.multiply(ex, np.negative(minus_inv), out=factors[1])
    # g . w_bar and e . w_bar at once: rows (g_x, g_y) and (e_x, e_y) times (a, b)
    parts = factors.reshape(2, 2, N) * ab
    dots = np.add(parts[:, 0], parts[:, 1])
    # per stage: v_const (v ~= e . w + v_const), J_phi . z_bar and phi_bar
    stage = np.empty((3, N))
    v_const, jz, phi_bar = stage[0], stage[1], stage[2]
    np.subtract(np.hypot(ab[0], ab[1]), dots[1], out=v_const)
    np.subtract(dots[0], theta_bar, out=jz)
    wrap_array(np.arctan2(ey, ex) - theta_bar, out=phi_bar)
    steps = stage[:, 1:] - stage[:, :-1]  # their changes from stage n-1 to n
    constants = np.empty((3, N))
    d_phi, d_dv, d_dphi = constants[0], constants[1], constants[2]
    np.subtract(phi_bar, jz, out=d_phi)
    d_dv[1:] = steps[0]
    d_dv[0] = v_const[0] - last_speed
    # phi_n - phi_{n-1} ~= J_n z_n - J_{n-1} z_{n-1}
    #                      + wrap(phi_bar_n - phi_bar_{n-1}) - (J_n zb_n - J_{n-1} zb_{n-1})
    np.subtract(wrap_array(steps[2], out=steps[2]), steps[1], out=d_dphi[1:])
    if last_phi is None:
        d_dphi[0] = 0.0
    else:
        d_dphi[0] = wrap_float(float(phi_bar[0]) - last_phi) - float(jz[0])
    return PolarInputTerms(
        factors, constants, phi_weight, dv_weight, dphi_weight, last_phi is not None
    )


def polar_input_terms(*args, **kwargs) -> dict[str, GaussNewtonTerms]:
    """``polar_input_factors(...)`` expanded into its three groups of ``GaussNewtonTerms``,
    ``"phi"``, ``"dv"`` and ``"dphi"``.

    Parameters
    ----------
    *args, **kwargs : the parameters of ``polar_input_factors``, passed on unchanged
    """
    return polar_input_factors(*args, **kwargs).groups()


class GaussNewtonGroups(Mapping):
    """Named Gauss–Newton groups: the polar input groups in factored form plus others.

    Reads like a dict of ``GaussNewtonTerms`` ("phi", "dv", "dphi" expanded on first
    access); ``polar`` and ``others`` give the parts as they are, for the QP writer.
    """

    __slots__ = ("_expanded", "others", "polar")

    def __init__(self, polar: PolarInputTerms | None = None, others: dict | None = None):
        self.polar = polar
        self.others = {} if others is None else others
        self._expanded = None

    def _polar_groups(self) -> dict[str, GaussNewtonTerms]:
        if self.polar is None:
            return {}
        if self._expanded is None:
            self._expanded = self.polar.groups()
        return self._expanded

    def __getitem__(self, name: str) -> GaussNewtonTerms:
        if self.polar is not None and name in POLAR_GROUPS:
            return self._polar_groups()[name]
        return self.others[name]

    def __iter__(self):
        if self.polar is not None:
            yield from POLAR_GROUPS
        yield from (name for name in self.others if name not in POLAR_GROUPS)

    def __len__(self) -> int:
        return sum(1 for _ in self)


@lru_cache(maxsize=128)
def _constant(n: int, value: float) -> np.ndarray:
    """A read-only (n,) array of ``value`` (weights repeat every step)."""
    out = np.full(n, value)
    out.setflags(write=False)
    return out

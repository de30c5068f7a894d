"""The polar robot's input costs as Gauss–Newton terms, and the rest damping.

In the internal inputs w = [a, b, omega] (``linearize.parametrisation``) the thesis's
costs on phi (eq. 4.6), Delta v and Delta phi (eq. 4.9) are not quadratic; they are
linearised as residuals around the point (``linearize.polar_input_factors``). Where the
linearisation speed is below the speed floor the direction is held and the phi terms'
gradient is 1 / speed_floor: a model only within about the floor of the point, which the
rest damping (a Levenberg–Marquardt term on a, b there) keeps the QP within.
"""

import numpy as np

from linearize import GaussNewtonTerms, polar_input_factors
from sqp_formation.config import MPCConfig
from sqp_formation.mpc_qp import GaussNewtonBlock
from sqp_formation.terms.base import LinearisationPoint, StructureBuilder, SubproblemParts, Term


def _phi_variables(states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    return np.column_stack([inputs[:, 0], inputs[:, 1], states[:-1, 2]])


def _previous(horizon: int) -> np.ndarray:
    return np.concatenate([[0], np.arange(horizon - 1)])  # row 0: its Jacobian is zero


def _dv_variables(states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    prev = _previous(inputs.shape[0])
    return np.column_stack([inputs[:, 0], inputs[:, 1], inputs[prev, 0], inputs[prev, 1]])


def _dphi_variables(states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    a_b_theta = _phi_variables(states, inputs)
    return np.column_stack([a_b_theta, a_b_theta[_previous(inputs.shape[0])]])


def polar_blocks() -> tuple[GaussNewtonBlock, ...]:
    """The polar input groups "phi" (a, b, theta), "dv" (a, b at n and n-1) and "dphi"
    (a, b, theta at n and n-1), one residual per stage."""
    return (
        GaussNewtonBlock("phi", _phi_variables),
        GaussNewtonBlock("dv", _dv_variables),
        GaussNewtonBlock("dphi", _dphi_variables),
    )


class PolarInputCosts(Term):
    """R_phi phi^2 (eq. 4.6) and R_eff on Delta v, Delta phi (eq. 4.9), linearised.

    Parameters
    ----------
    mpc : the weights (``input_weight[1]``, ``effort_weight[:2]``) and the speed floor
    """

    def __init__(self, mpc: MPCConfig):
        self.phi_weight = mpc.input_weight[1]
        self.dv_weight, self.dphi_weight = mpc.effort_weight[0], mpc.effort_weight[1]
        self.speed_floor = mpc.speed_floor

    def declare(self, builder: StructureBuilder) -> None:
        """The three polar groups."""
        builder.add_gauss_newton(polar_blocks())

    def contribute(self, point: LinearisationPoint, parts: SubproblemParts) -> None:
        """The groups' factors at the point; Delta phi_0 against the last command's phi
        only when the robot was moving (at rest its phi is undefined)."""
        last_v, last_phi = point.last_command[0], point.last_command[1]
        parts.polar = polar_input_factors(
            point.wbar,
            point.xbar[:-1, 2],
            point.direction,
            point.speed,
            last_speed=last_v,
            last_phi=last_phi if last_v >= self.speed_floor else None,
            phi_weight=self.phi_weight,
            dv_weight=self.dv_weight,
            dphi_weight=self.dphi_weight,
        )


def _rest_variables(states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    return inputs[:, :2].reshape(-1, 1)


class RestDamping(Term):
    """mu ||(a_n, b_n) - (a_bar_n, b_bar_n)||^2 at the stages linearised below the speed
    floor (``SQPConfig.rest_damping``): a trust region where the phi model holds.

    Parameters
    ----------
    weight : mu per (m/s)^2 and stage, > 0
    horizon : N
    """

    def __init__(self, weight: float, horizon: int):
        self.weight = weight
        self._ones = np.ones((2 * horizon, 1))  # the Jacobian of w - wbar, read-only
        self._ones.setflags(write=False)

    def declare(self, builder: StructureBuilder) -> None:
        """One residual per a_n and b_n."""
        builder.add_gauss_newton((GaussNewtonBlock("rest_prox", _rest_variables),))

    def contribute(self, point: LinearisationPoint, parts: SubproblemParts) -> None:
        """The damping where the point crawls; nothing where every stage is fast."""
        fast = point.fast
        if np.count_nonzero(fast) == fast.size:  # fast.all(), without its overhead
            return
        weight = np.where(fast, 0.0, self.weight).repeat(2)
        parts.gauss_newton["rest_prox"] = GaussNewtonTerms(
            self._ones, -point.wbar[:, :2].reshape(-1), weight
        )

"""The tracking cost and the dynamics: the parts of the QP that are exact."""

import numpy as np

from linearize import AffineDynamics
from linearize.angles import wrap_array
from sqp_formation.terms.base import LinearisationPoint, SubproblemParts, Term


class Tracking(Term):
    """Initial state (eq. 4.8a), dynamics (4.8b), goal tracking (4.6) and Delta u_0 (4.9).

    The internal model is linear, so its affine form is the same at every point. The goal
    heading is unwrapped next to each stage's linearisation heading, so the quadratic
    penalises the wrapped error. For the polar robot Delta u_0's reference is exact only
    in omega; its a, b parts are Gauss–Newton terms (``PolarInputCosts``).

    Parameters
    ----------
    dynamics : the internal model's affine form over the horizon
    polar : inputs [a, b, omega] of the polar robot (else the single integrator's)
    """

    def __init__(self, dynamics: AffineDynamics, polar: bool):
        self.dynamics = dynamics
        self.polar = polar

    def contribute(self, point: LinearisationPoint, parts: SubproblemParts) -> None:
        """State, dynamics, goal, heading targets and the Delta u_0 reference."""
        f = parts.fields
        f["state0"] = point.state
        f["dynamics"] = self.dynamics
        f["goal"] = point.goal
        if self.polar:
            theta = point.xbar[:, 2]
            f["heading_targets"] = theta - wrap_array(theta - point.goal[2])
            f["effort_reference"] = np.array([0.0, 0.0, point.last_command[2]])
        else:
            f["heading_targets"] = None
            f["effort_reference"] = point.last_command

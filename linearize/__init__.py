"""Pure linearisation math for the convexified MPC.

Nothing here knows about solvers, files or the network: every function takes arrays and
returns arrays, vectorised over the prediction horizon.
"""

from linearize.angles import wrap_angle
from linearize.dynamics import AffineDynamics, linearize_dynamics
from linearize.gauss_newton import (
    GaussNewtonGroups,
    GaussNewtonTerms,
    PolarInputTerms,
    polar_input_factors,
    polar_input_terms,
    velocity_directions,
)
from linearize.halfplanes import HalfPlanes, buffered_halfplanes, circle_halfplanes
from linearize.models import PolarKinematics, SingleIntegrator, WorldVelocityKinematics
from linearize.parametrisation import speed_polygon, to_polar, to_world_velocity

__all__ = [
    "AffineDynamics",
    "GaussNewtonGroups",
    "GaussNewtonTerms",
    "HalfPlanes",
    "PolarInputTerms",
    "PolarKinematics",
    "SingleIntegrator",
    "WorldVelocityKinematics",
    "buffered_halfplanes",
    "circle_halfplanes",
    "linearize_dynamics",
    "polar_input_factors",
    "polar_input_terms",
    "speed_polygon",
    "to_polar",
    "to_world_velocity",
    "velocity_directions",
    "wrap_angle",
]

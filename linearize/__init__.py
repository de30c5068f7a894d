"""Pure linearisation math for the convexified MPC.

Nothing here knows about solvers, files or the network: every function takes arrays and
returns arrays, vectorised over the prediction horizon.
"""

from linearize.angles import wrap_angle
from linearize.dynamics import AffineDynamics, linearize_dynamics
from linearize.halfplanes import HalfPlanes, circle_halfplanes
from linearize.models import PolarKinematics, SingleIntegrator

__all__ = [
    "AffineDynamics",
    "HalfPlanes",
    "PolarKinematics",
    "SingleIntegrator",
    "circle_halfplanes",
    "linearize_dynamics",
    "wrap_angle",
]

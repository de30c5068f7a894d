"""SQP drivers: how many convex subproblems a control step solves, and which one it keeps.

A driver chooses the terms of the convexified problem (``terms``) and runs the
iteration over them (``drive``); the controller gathers the step's inputs before and
commits the outcome after. ``DRIVERS`` maps ``SQPConfig.mode`` to the driver class.
"""

from sqp_formation.drivers.base import Drive, Operations, TermSetup
from sqp_formation.drivers.real_time import RealTimeIteration
from sqp_formation.drivers.strategies import HoldCheck, HoldStillRecovery, NoHoldCheck
from sqp_formation.drivers.trust_region import TrustRegionSQP

DRIVERS = {"rti": RealTimeIteration, "converged": TrustRegionSQP}

__all__ = [
    "DRIVERS",
    "Drive",
    "HoldCheck",
    "HoldStillRecovery",
    "NoHoldCheck",
    "Operations",
    "RealTimeIteration",
    "TermSetup",
    "TrustRegionSQP",
]

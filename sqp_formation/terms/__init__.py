"""The convexified problem of one SQP iteration, piece by piece.

Each term is one piece of the problem linearised around a ``LinearisationPoint``: it
declares its QP blocks once (``declare``, so the sparsity pattern is fixed at setup) and
writes its values into the subproblem every iteration (``contribute``). ``assemble``
loops over the terms a driver chose; nothing here knows which SQP mode chose them.
"""

from sqp_formation.terms.base import (
    LinearisationPoint,
    StructureBuilder,
    SubproblemParts,
    Term,
    assemble,
    declare_all,
)
from sqp_formation.terms.bounds import InputBounds, TrustRegion
from sqp_formation.terms.formation import FormationTerms, formation_blocks
from sqp_formation.terms.halfplanes import ObstacleHalfPlanes, RobotHalfPlanes
from sqp_formation.terms.polar import PolarInputCosts, RestDamping, polar_blocks
from sqp_formation.terms.speed import SpeedPolygon
from sqp_formation.terms.tracking import Tracking

__all__ = [
    "FormationTerms",
    "InputBounds",
    "LinearisationPoint",
    "ObstacleHalfPlanes",
    "PolarInputCosts",
    "RestDamping",
    "RobotHalfPlanes",
    "SpeedPolygon",
    "StructureBuilder",
    "SubproblemParts",
    "Term",
    "Tracking",
    "TrustRegion",
    "assemble",
    "declare_all",
    "formation_blocks",
    "polar_blocks",
]

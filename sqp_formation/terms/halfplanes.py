"""Obstacle circles (eq. 4.11a) and neighbours (eqs. 4.12, 4.13) as half-planes."""

import numpy as np

from linearize import circle_halfplanes
from sqp_formation.config import AvoidanceConfig
from sqp_formation.neighbours import no_robot_terms, robot_halfplanes
from sqp_formation.subproblem import HalfPlaneTerms
from sqp_formation.terms.base import LinearisationPoint, StructureBuilder, SubproblemParts, Term


class ObstacleHalfPlanes(Term):
    """At every predicted step, the tangent to each obstacle's circle (radius plus the
    keep-out r_safety) facing the linearisation point; unused slots are inactive.

    Parameters
    ----------
    slots : obstacle slots S (the nearest obstacles get one)
    horizon : N
    keep_out : r_safety (m)
    """

    def __init__(self, slots: int, horizon: int, keep_out: float):
        self.slots, self.horizon, self.keep_out = slots, horizon, keep_out
        # which slots are used, by the number of obstacles given one (read-only, so the
        # QP writes an unchanged pattern of active rows only once)
        self._active = []
        for used in range(slots + 1):
            active = np.zeros((slots, horizon), dtype=bool)
            active[:used] = True
            active.setflags(write=False)
            self._active.append(active)

    def declare(self, builder: StructureBuilder) -> None:
        """S rows per step."""
        builder.add_halfplanes("obstacle", self.slots)

    def contribute(self, point: LinearisationPoint, parts: SubproblemParts) -> None:
        """The half-planes of the obstacles given a slot, zero rows for the others."""
        S, N = self.slots, self.horizon
        if not S:
            return
        centres, radii = point.centres, point.radii
        k = centres.shape[0]
        if k:
            hp = circle_halfplanes(
                point.xbar[None, 1:, :2], centres, (radii + self.keep_out)[:, None]
            )
        if k == S:  # every slot used: the arrays as they are
            normal, offset = hp.normal, hp.offset
        else:
            normal = np.zeros((S, N, 2))
            offset = np.zeros((S, N))
            if k:
                normal[:k], offset[:k] = hp.normal, hp.offset
        parts.halfplanes["obstacle"] = HalfPlaneTerms(normal, offset, self._active[k])


class RobotHalfPlanes(Term):
    """Half-planes against the neighbours' aligned plans, per ``AvoidanceConfig.mode``
    (``neighbours.robot_halfplanes``), with their give-way price.

    Parameters
    ----------
    avoidance : AvoidanceConfig
    robot_id : my id (the buffered mode's tie-break)
    slots : neighbour slots per step
    horizon : N
    keep_out : r_safety + ``avoidance.safety_margin`` (m; ``ControllerConfig.robot_keep_out``)
    """

    def __init__(
        self, avoidance: AvoidanceConfig, robot_id: int, slots: int, horizon: int, keep_out: float
    ):
        self.avoidance, self.robot_id = avoidance, robot_id
        self.slots, self.horizon, self.keep_out = slots, horizon, keep_out

    def declare(self, builder: StructureBuilder) -> None:
        """``slots`` rows per step."""
        builder.add_halfplanes("robot", self.slots)

    def contribute(self, point: LinearisationPoint, parts: SubproblemParts) -> None:
        """The most pressing neighbours' half-planes; inactive rows without neighbours."""
        if not self.slots:
            return
        if point.neighbours is None:
            parts.halfplanes["robot"] = no_robot_terms(self.slots, self.horizon)
            return
        parts.halfplanes["robot"] = robot_halfplanes(
            self.avoidance,
            self.robot_id,
            point.neighbours,
            point.xbar[1:, :2],
            self.keep_out,
            self.slots,
        )

"""What constrains and shapes one step's plan in the reference's NLP, beyond model and goal."""

from dataclasses import dataclass

import numpy as np

from sqp_formation.config import ControllerConfig
from sqp_formation.neighbours import NeighbourPlans, robot_halfplanes
from sqp_formation.problem import FormationTargets, RobotCircles
from sqp_formation.subproblem import HalfPlaneTerms


@dataclass(frozen=True)
class StepProblem:
    """What constrains and shapes one step's plan, beyond the model and the goal.

    Attributes
    ----------
    centres : (S, N, 2) predicted centres of the obstacles given a slot, k+1..k+N (m)
    radii : (S,) their radii r_obstacle (m), without r_safety
    robots : robot constraints: ``HalfPlaneTerms`` (buffered mode), ``RobotCircles``
        (one-sided, priority) or None (off, or no neighbour)
    formation : ``FormationTargets`` or None
    neighbours : the neighbours within the communication radius
    """

    centres: np.ndarray
    radii: np.ndarray
    robots: HalfPlaneTerms | RobotCircles | None
    formation: FormationTargets | None
    neighbours: NeighbourPlans


def robot_constraints(
    config: ControllerConfig,
    robot_id: int,
    neighbours: NeighbourPlans,
    linearisation_positions: np.ndarray,
) -> HalfPlaneTerms | RobotCircles | None:
    """The robot constraints of the true problem for the avoidance mode.

    Parameters
    ----------
    config : the configuration (``avoidance`` mode and slots, r_safety)
    robot_id : my id (priority mode: only lower ids are avoided)
    neighbours : from ``gather_neighbours``
    linearisation_positions : (N, 2) the initial guess's positions at k+1..k+N (m): the
        convex controller's linearisation point. Used by the half-planes wherever the
        controller uses it, and, as there, to choose which neighbours fill the ``slots``
        at each step when there are more of them

    Returns
    -------
    buffered: ``robot_halfplanes`` exactly as the convex controller calls it;
    one_sided / priority: ``RobotCircles`` (2 r_safety around each valid sample given a
    slot; priority: lower ids only); off or no neighbour: None.
    """
    avoid = config.avoidance
    slots = avoid.slots
    if slots == 0 or neighbours.count == 0:
        return None
    keep_out = config.robot_keep_out
    if avoid.mode == "buffered":
        return robot_halfplanes(
            avoid, robot_id, neighbours, linearisation_positions, keep_out, slots
        )
    mask = neighbours.valid.copy()
    if avoid.mode == "priority":
        mask &= (neighbours.ids < robot_id)[:, None]
    centres = neighbours.positions
    if neighbours.count > slots:
        diff = linearisation_positions[None] - centres
        gap = np.where(mask, np.hypot(diff[..., 0], diff[..., 1]), np.inf)
        order = np.argsort(gap, axis=0, kind="stable")[:slots]  # (slots, N)
        centres = np.take_along_axis(centres, order[..., None], axis=0)
        mask = np.take_along_axis(mask, order, axis=0)
    return RobotCircles(centres, mask, 2.0 * keep_out)


__all__ = ["StepProblem", "robot_constraints"]

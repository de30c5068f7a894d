"""What one control step is given, gathered once for every controller.

The obstacles predicted over the horizon and the ones given a slot, the neighbours' plans
aligned to my prediction times and the formation neighbours' plans: ``gather`` builds them
from a controller's memory (the plan it shared last, its formation neighbours) and what
arrived this step, so the convex controller and the nonlinear reference see the same step.
"""

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from sqp_formation.config import ControllerConfig
from sqp_formation.controller_base import ControllerBase
from sqp_formation.messages import HEADING_COLUMN, PlanMessage, align_many
from sqp_formation.neighbours import NeighbourPlans
from sqp_formation.obstacles import Obstacle, obstacle_arrays, predict_centres
from sqp_formation.records import fast_init


class FormationTargets(NamedTuple):
    """The formation neighbours' aligned plans at my prediction times k+1..k+N.

    A tuple, so ``desired, states, valid = targets`` unpacks it.

    Attributes
    ----------
    desired : (F,) desired distances d_ij (m)
    states : (F, N, nx) the neighbours' predicted states at k+1..k+N (m, m, rad); nx = 2
        (positions only) when they do not all send the same state dimension
    valid : (F, N) bool, which of them are backed by what the neighbours sent
    """

    desired: np.ndarray
    states: np.ndarray
    valid: np.ndarray


def has_heading(states: np.ndarray) -> bool:
    """Whether formation ``states`` (F, N, nx) carry a heading (column ``HEADING_COLUMN``)
    for the formation's heading term."""
    return states.shape[-1] > HEADING_COLUMN


@dataclass(frozen=True)
class RobotCircles:
    """True robot keep-out constraints ||p_n - centre|| >= radius where ``active``.

    Attributes
    ----------
    centres : (C, N, 2) the neighbours' aligned positions at k+1..k+N (m)
    active : (C, N) bool, the rows that constrain (valid samples given a slot)
    radius : 2 r_safety (m)
    """

    centres: np.ndarray
    active: np.ndarray
    radius: float


def formation_targets(
    config: ControllerConfig,
    neighbours: dict[int, float],
    messages: Sequence[PlanMessage],
    k: int,
) -> FormationTargets | None:
    """Align the formation neighbours' messages to my prediction times k+1..k+N.

    Parameters
    ----------
    config : the configuration (horizon N, ``avoidance.interpolate``)
    neighbours : sender id -> desired distance d_ij (m), as given to ``set_formation``
    messages : the messages received this step (any sender)
    k : my control step

    Returns
    -------
    ``FormationTargets`` over the neighbours whose message arrived (sorted by id), or
    None when there are no formation neighbours or no message from any of them.
    """
    if not neighbours:
        return None
    by_sender = {m.sender: m for m in messages if m.sender in neighbours}
    if not by_sender:
        return None
    ids = sorted(by_sender)
    N = config.mpc.horizon
    plans = [by_sender[j] for j in ids]
    # neighbours of another model (a planar robot without a heading beside polar ones):
    # their positions only, and no heading term (``has_heading``)
    columns = None if len({m.nx for m in plans}) == 1 else 2
    states, valid = align_many(plans, k, N, config.avoidance.interpolate, columns)
    desired = np.array([neighbours[j] for j in ids], dtype=float)
    return FormationTargets(desired, states[:, 1:], valid[:, 1:])


@fast_init
@dataclass(frozen=True)
class StepInputs:
    """What one control step is given, aligned to my prediction times k+1..k+N.

    Attributes
    ----------
    predicted : (K, N, 2) every obstacle's centre predicted at constant velocity (m)
    radii : (K,) their radii r_obstacle (m), without r_safety
    slots : (S,) int, sorted indices of the obstacles given a QP slot (all when K <= S)
    neighbours : the neighbours within the communication radius (formation neighbours
        always), aligned against the plan I shared last
    formation : the formation neighbours' aligned plans, or None
    messages : every message received this step, as received (the safety layer reads
        all of them, not only the slotted neighbours')
    """

    predicted: np.ndarray
    radii: np.ndarray
    slots: np.ndarray
    neighbours: NeighbourPlans
    formation: FormationTargets | None
    messages: Sequence[PlanMessage] = ()

    @property
    def slot_centres(self) -> np.ndarray:
        """(S, N, 2) predicted centres of the obstacles given a slot (m)."""
        if self.slots.size == self.radii.size:  # every obstacle has a slot: 0..K-1
            return self.predicted
        return self.predicted[self.slots]

    @property
    def slot_radii(self) -> np.ndarray:
        """(S,) radii of the obstacles given a slot (m)."""
        if self.slots.size == self.radii.size:
            return self.radii
        return self.radii[self.slots]


def gather(
    controller: ControllerBase,
    state: np.ndarray,
    obstacles: Sequence[Obstacle],
    messages: Sequence[PlanMessage],
    k: int,
) -> StepInputs:
    """The obstacles, neighbours and formation targets of ``controller``'s step ``k``.

    Parameters
    ----------
    controller : the controller whose step it is (its configuration, id, the plan it
        shared last and its formation neighbours are read, nothing is changed)
    state : (nx,) measured state (checked)
    obstacles : the obstacles as seen now; moving ones are predicted at constant velocity
    messages : the neighbours' messages as received (my own is ignored)
    k : my control step
    """
    config = controller.config
    centres, velocities, radii = obstacle_arrays(obstacles)
    predicted = predict_centres(centres, velocities, controller.prediction_times)  # (K, N, 2)
    slots = controller._nearest(state, centres, radii)
    neighbours = controller._neighbours(state, messages, k)
    formation = formation_targets(config, controller._formation, messages, k)
    return StepInputs(predicted, radii, slots, neighbours, formation, messages)


__all__ = [
    "FormationTargets",
    "NeighbourPlans",
    "RobotCircles",
    "StepInputs",
    "formation_targets",
    "gather",
]

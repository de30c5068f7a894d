"""Neighbours' messages -> aligned plans -> robot half-planes (thesis eqs. 4.12, 4.13).

Per control step: the messages received (sent at k-1) are culled to those within the
communication radius, the nearest ``max_neighbours`` get a slot, and each is aligned to my
prediction times (``messages.align``). The half-planes then follow the avoidance mode:

- ``buffered``: from my *shared* plan and the neighbour's, both aligned the same way, the
  same separating line for both robots (``linearize.buffered_halfplanes``);
- ``one_sided``: my predicted position keeps 2 r_safety from the neighbour's, the
  half-plane tangent to that circle facing my linearisation point (as for an obstacle);
- ``priority``: one-sided, but only against neighbours with a lower id: they go first and
  I keep out of their plans.
"""

from dataclasses import dataclass

import numpy as np

from linearize import buffered_halfplanes, circle_halfplanes
from sqp_formation.config import AvoidanceConfig
from sqp_formation.messages import PlanMessage, align
from sqp_formation.subproblem import HalfPlaneTerms


@dataclass(frozen=True)
class AlignedNeighbours:
    """The neighbours given a slot this step.

    Attributes
    ----------
    ids : (K,) sender ids
    positions : (K, N, 2) their positions at my prediction times k+1..k+N (m)
    valid : (K, N) which of those are backed by what they sent
    mine : (N, 2) my own shared plan at the same times, or None (one-sided, or nothing
        sent yet)
    mine_valid : (N,) bool or None
    """

    ids: np.ndarray
    positions: np.ndarray
    valid: np.ndarray
    mine: np.ndarray | None
    mine_valid: np.ndarray | None

    @property
    def count(self) -> int:
        return int(self.ids.size)


def select_and_align(
    config: AvoidanceConfig,
    my_id: int,
    my_position: np.ndarray,
    my_message: PlanMessage | None,
    messages,
    step: int,
    horizon: int,
) -> AlignedNeighbours:
    """Cull, rank and align the received messages (see module docstring)."""
    N = horizon
    others = [m for m in messages if m.sender != my_id]
    if config.slots == 0 or not others:
        return AlignedNeighbours(
            np.zeros(0, int), np.zeros((0, N, 2)), np.zeros((0, N), bool), None, None
        )
    last_seen = np.array([m.states[0, :2] for m in others])
    dist = np.hypot(*(last_seen - my_position[:2]).T)
    near = np.flatnonzero(dist <= config.communication_radius)
    near = near[np.argsort(dist[near], kind="stable")][: config.slots]
    ids = np.array([others[i].sender for i in near], dtype=int)
    positions = np.zeros((near.size, N, 2))
    valid = np.zeros((near.size, N), dtype=bool)
    for row, i in enumerate(near):
        states, ok = align(others[i], step, N, config.interpolate)
        positions[row], valid[row] = states[1:, :2], ok[1:]
    mine = mine_valid = None
    if config.mode == "buffered" and my_message is not None:
        states, ok = align(my_message, step, N, config.interpolate)
        mine, mine_valid = states[1:, :2], ok[1:]
    return AlignedNeighbours(ids, positions, valid, mine, mine_valid)


def robot_halfplanes(
    config: AvoidanceConfig,
    my_id: int,
    neighbours: AlignedNeighbours,
    linearisation_positions: np.ndarray,
    safety_radius: float,
    slots: int,
) -> HalfPlaneTerms:
    """Half-planes for the neighbour slots, (slots, N, ...) with unused slots inactive.

    Parameters
    ----------
    linearisation_positions : (N, 2) my linearisation positions at k+1..k+N (m)
    safety_radius : r_safety (m); robot centres are kept 2 r_safety apart
    """
    N = linearisation_positions.shape[0]
    normal = np.zeros((slots, N, 2))
    offset = np.zeros((slots, N))
    active = np.zeros((slots, N), dtype=bool)
    K = neighbours.count
    if K == 0:
        return HalfPlaneTerms(normal, offset, active)
    if config.mode == "buffered" and neighbours.mine is not None:
        sign = np.where(my_id < neighbours.ids, 1.0, -1.0)  # opposite for the partner
        tie = np.zeros((K, N, 2))
        tie[..., 0] = sign[:, None]
        hp = buffered_halfplanes(
            np.broadcast_to(neighbours.mine, neighbours.positions.shape),
            neighbours.positions,
            safety_radius,
            tie,
            propagate=True,
            mine_first=my_id < neighbours.ids,
        )
        mask = neighbours.valid & neighbours.mine_valid[None]
    else:  # one-sided (and the buffered mode's first step, before I have shared a plan)
        hp = circle_halfplanes(
            linearisation_positions[None], neighbours.positions, 2.0 * safety_radius
        )
        mask = neighbours.valid
        if config.mode == "priority":  # only robots with a lower id bind me
            mask = mask & (neighbours.ids < my_id)[:, None]
    normal[:K], offset[:K], active[:K] = hp.normal, hp.offset, mask
    return HalfPlaneTerms(normal, offset, active)

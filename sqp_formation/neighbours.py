"""Neighbours' messages -> aligned plans -> robot half-planes (thesis eqs. 4.12, 4.13).

Per control step: the messages received (sent at k-1) from robots within the
communication radius are aligned to my prediction times (``messages.align_many``), a
half-plane is computed against every one of them at every predicted step, and at each
step the ``max_neighbours`` most pressing ones (the nearest plans at that step) fill the
QP's neighbour slots. Choosing per step rather than per robot keeps every close encounter
constrained even in a crowd, where a fixed set of robots would miss one coming head-on.

The half-planes follow the avoidance mode:

- ``buffered``: from my *shared* plan and the neighbour's, both aligned the same way, the
  same separating line for both robots (``linearize.buffered_halfplanes``), which keeps
  the pair 2 r_safety apart whenever both satisfy their constraints. Where the two plans
  already conflict the last conflict-free direction is kept and the robot with the lower
  id goes first;
- ``one_sided``: my predicted position keeps 2 r_safety from the neighbour's, the
  half-plane tangent to that circle facing my linearisation point (as for an obstacle);
- ``priority``: one-sided, but only against neighbours with a lower id: they go first and
  I keep out of their plans.
"""

from collections.abc import Collection
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from linearize import buffered_halfplanes, circle_halfplanes
from sqp_formation.config import AvoidanceConfig
from sqp_formation.messages import PlanMessage, shared_batch
from sqp_formation.messages import align_many as _align_many
from sqp_formation.records import fast_init
from sqp_formation.subproblem import HalfPlaneTerms


@fast_init
@dataclass(frozen=True)
class NeighbourPlans:
    """The neighbours within the communication radius this step.

    Attributes
    ----------
    ids : (C,) sender ids
    positions : (C, N, 2) their positions at my prediction times k+1..k+N (m)
    valid : (C, N) which of those are backed by what they sent
    mine : (N, 2) my own shared plan at the same times (buffered mode), or None
    mine_valid : (N,) bool or None
    """

    ids: np.ndarray
    positions: np.ndarray
    valid: np.ndarray
    mine: np.ndarray | None
    mine_valid: np.ndarray | None

    @property
    def count(self) -> int:
        """Number C of neighbours."""
        return int(self.ids.size)


def gather_neighbours(
    config: AvoidanceConfig,
    my_id: int,
    my_position: np.ndarray,
    my_message: PlanMessage | None,
    messages,
    step: int,
    horizon: int,
    always: Collection[int] = (),
) -> NeighbourPlans:
    """Cull the received messages to the communication radius and align them.

    Parameters
    ----------
    config : avoidance settings (``communication_radius``, ``mode``, ``interpolate``,
        ``slots``); with no robot slots no neighbour is kept
    my_id : my robot id; a message of mine among ``messages`` is ignored
    my_position : (>= 2,) my measured position (x, y) in m
    my_message : the plan I shared last step (aligned beside the neighbours' in buffered
        mode), or None
    messages : the ``PlanMessage`` objects received, as sent at earlier steps
    step : my control step k, to which the plans are aligned
    horizon : my prediction horizon N (steps)
    always : sender ids kept whatever their distance (formation neighbours)

    Returns
    -------
    NeighbourPlans at my prediction times k+1..k+N.
    """
    N = horizon
    r2 = config.communication_radius_squared
    x, y = float(my_position[0]), float(my_position[1])
    near = []
    batch = shared_batch(messages) if config.slots else None
    if batch is not None:
        # the shared batch's stacked positions, in one pass (the bits of message by message)
        positions, senders = batch.positions, batch.senders
        dx = positions[:, 0] - x
        dy = positions[:, 1] - y
        keep = dx * dx + dy * dy <= r2
        if always:
            keep |= np.isin(senders, np.fromiter(always, np.int64, len(always)))
        keep &= senders != my_id
        near = [batch[c] for c in np.flatnonzero(keep).tolist()]
    elif config.slots:
        for m in messages:
            if m.sender != my_id:
                dx, dy = m.states[0, 0] - x, m.states[0, 1] - y
                if dx * dx + dy * dy <= r2 or m.sender in always:
                    near.append(m)
    with_mine = config.mode == "buffered" and my_message is not None and bool(near)
    aligned = [*near, my_message] if with_mine else near
    if not aligned:
        return _no_neighbours(N)
    states, valid = _align_many(aligned, step, N, config.interpolate, columns=2)
    mine = mine_valid = None
    if with_mine:
        mine, mine_valid = states[-1, 1:], valid[-1, 1:]
        states, valid = states[:-1], valid[:-1]
    ids = np.array([m.sender for m in near], dtype=int)
    return NeighbourPlans(ids, states[:, 1:], valid[:, 1:], mine, mine_valid)


def robot_halfplanes(
    config: AvoidanceConfig,
    my_id: int,
    plans: NeighbourPlans,
    linearisation_positions: np.ndarray,
    safety_radius: float,
    slots: int,
) -> HalfPlaneTerms:
    """Half-planes for the neighbour slots, (slots, N, ...); unused entries inactive.

    Parameters
    ----------
    config : avoidance settings (``mode``, ``right_hand_bias``, ``give_way``)
    my_id : my robot id (the lower id of a pair goes first; ``give_way`` prices by id)
    plans : the neighbours' aligned plans from ``gather_neighbours``
    linearisation_positions : (N, 2) my linearisation positions at k+1..k+N (m)
    safety_radius : r_safety (m); robot centres are kept 2 r_safety apart
    slots : neighbour slots S in the QP; with more neighbours than slots the nearest fill
        them at each predicted step
    """
    N = linearisation_positions.shape[0]
    C = plans.ids.size
    if C == 0 or slots == 0:
        return no_robot_terms(slots, N)
    lower = plans.ids < my_id  # the neighbours that go before me
    if config.mode == "buffered" and plans.mine is not None:
        mine = plans.mine[None]  # (1, N, 2), broadcast against the C neighbours
        ahead = my_id < plans.ids  # I go first
        hp = buffered_halfplanes(
            mine,
            plans.positions,
            safety_radius,
            _tie_break(ahead.tobytes()),
            propagate=True,
            mine_first=ahead,
            bias=config.right_hand_bias,
        )
        mask = plans.valid & plans.mine_valid[None]
        gap = None if C <= slots else _distance(mine - plans.positions)
    else:  # one-sided (and the buffered mode's first step, before I have shared a plan)
        hp = circle_halfplanes(linearisation_positions[None], plans.positions, 2.0 * safety_radius)
        mask = plans.valid
        if config.mode == "priority":  # only robots with a lower id bind me
            mask = mask & lower[:, None]
        gap = None if C <= slots else _distance(linearisation_positions[None] - plans.positions)
    # my slack against a neighbour that gives way to me (a higher id) is cheaper; at 1 the
    # terms carry no price and the QP keeps its base weights
    give_way = config.give_way != 1.0
    if C <= slots:
        if C == slots:  # every slot used: the arrays as they are
            normal, offset, active = hp.normal, hp.offset, mask
        else:
            normal, offset, active = _padded(slots, hp.normal, hp.offset, mask)
        price = None
        if give_way:
            price = _give_way_price(lower.tobytes(), float(config.give_way), slots, N)
        return HalfPlaneTerms(normal, offset, active, price)
    # at every step the nearest `slots` neighbours (among the constraining ones) get a slot
    gap = np.where(mask, gap, np.inf)
    order = np.argsort(gap, axis=0, kind="stable")[:slots]  # (slots, N)
    normal = np.take_along_axis(hp.normal, order[..., None], axis=0)
    offset = np.take_along_axis(hp.offset, order, axis=0)
    active = np.take_along_axis(mask, order, axis=0)
    price = None
    if give_way:  # each slot's neighbour, per step
        price = np.where(lower, 1.0, 1.0 / config.give_way)[order]
    return HalfPlaneTerms(normal, offset, active, price)


def _distance(diff: np.ndarray) -> np.ndarray:
    """(...) lengths of the vectors ``diff`` (..., 2) (m)."""
    return np.hypot(diff[..., 0], diff[..., 1])


@lru_cache(maxsize=256)
def _tie_break(ahead: bytes) -> np.ndarray:
    """(C, 1, 2) the buffered split's normals where two shared positions coincide: +x
    when I go first (``ahead``: the bytes of a (C,) bool array), -x when the neighbour
    does (its opposite); read-only, made once per pattern."""
    first = np.frombuffer(ahead, dtype=bool)
    tie = np.zeros((first.size, 1, 2))
    tie[:, 0, 0] = np.where(first, 1.0, -1.0)
    tie.setflags(write=False)
    return tie


@lru_cache(maxsize=256)
def _give_way_price(lower: bytes, give_way: float, slots: int, horizon: int) -> np.ndarray:
    """(slots, N) factor on the slack price of each neighbour slot: 1 against a neighbour
    with a lower id, 1 / ``give_way`` against one with a higher id, 1 for the empty slots
    (their slack is pinned to 0); ``lower`` is the bytes of the C neighbours' (C,) bool
    "the id is lower than mine". Read-only, made once per pattern."""
    first = np.frombuffer(lower, dtype=bool)
    price = np.ones((slots, horizon))
    price[: first.size] = np.where(first, 1.0, 1.0 / give_way)[:, None]
    price.setflags(write=False)
    return price


def _padded(slots: int, normal: np.ndarray, offset: np.ndarray, active: np.ndarray):
    """The C < ``slots`` neighbours' rows (C, N, ...) in the first slots of (slots, N, ...)
    arrays, the others zero and inactive."""
    C, N = active.shape
    out_normal = np.zeros((slots, N, 2))
    out_offset = np.zeros((slots, N))
    out_active = np.zeros((slots, N), dtype=bool)
    out_normal[:C], out_offset[:C], out_active[:C] = normal, offset, active
    return out_normal, out_offset, out_active


@lru_cache(maxsize=32)
def _no_neighbours(horizon: int) -> NeighbourPlans:
    """No neighbour this step (read-only, one object per horizon)."""
    arrays = (np.zeros(0, int), np.zeros((0, horizon, 2)), np.zeros((0, horizon), bool))
    for a in arrays:
        a.setflags(write=False)
    return NeighbourPlans(*arrays, None, None)


@lru_cache(maxsize=32)
def no_robot_terms(slots: int, horizon: int) -> HalfPlaneTerms:
    """Unused neighbour slots, (slots, N): all inactive; one read-only object per shape, so
    the QP writes it once (``MPCQuadraticProgram.write`` skips what it wrote last)."""
    arrays = (
        np.zeros((slots, horizon, 2)),
        np.zeros((slots, horizon)),
        np.zeros((slots, horizon), dtype=bool),
    )
    for a in arrays:
        a.setflags(write=False)
    return HalfPlaneTerms(*arrays)

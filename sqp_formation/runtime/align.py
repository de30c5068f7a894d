"""Received plans re-expressed on my step grid by their time stamps, and silent neighbours.

The controller aligns plans by step indices (``messages.align``): a sample with index i of a
plan made at step s describes my step s + i. In the runtime the senders step on their own
clocks with their own phases, so ``retime`` resamples a plan at my prediction times
t_k + n dt, n = 0..N, from its stamp (``PlanMessage.time``, the sender's clock at its
step) and returns a plan "made at my step k" that the unchanged controller aligns exactly.
"""

import numpy as np

from sqp_formation.messages import HEADING_COLUMN, PlanMessage
from sqp_formation.obstacles import Obstacle


def _sample(indices: np.ndarray, states: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The plan at fractional sender indices ``p`` (P,), linear between samples (and
    extrapolated along the end segments); the heading along the shorter turn, on the
    branch of the earlier sample (never wrapped: the controller compares raw headings)."""
    values = states.copy()
    polar = states.shape[1] == 3
    if polar:
        values[:, HEADING_COLUMN] = np.unwrap(states[:, HEADING_COLUMN])
    if indices.size == 1:
        return np.repeat(values, p.size, axis=0)
    seg = np.clip(np.searchsorted(indices, p, side="right") - 1, 0, indices.size - 2)
    left, right = indices[seg], indices[seg + 1]
    w = ((p - left) / (right - left))[:, None]
    out = values[seg] * (1.0 - w) + values[seg + 1] * w
    if polar:  # on the branch of the earlier sample, as ``messages.align`` does
        h = HEADING_COLUMN
        out[:, h] += states[seg, h] - values[seg, h]
    return out


def retime(
    message: PlanMessage,
    now: float,
    step: int,
    dt: float,
    horizon: int,
    interpolate: bool,
    hold: float | None = None,
    force: bool = False,
) -> PlanMessage | None:
    """``message`` re-expressed as if made at my step ``step``, whose time is ``now``.

    Parameters
    ----------
    message : a neighbour's plan; ``message.time`` is its sender's clock at its step (s)
    now : my clock at my step ``step`` (s); both clocks must agree (``docs/runtime.md``)
    step : my control step k
    dt : the sampling time Delta T of both plans (s)
    horizon : my horizon N (steps)
    interpolate : the controller's alignment mode. With interpolation every row n = 0..N
        inside the plan's time span is resampled; without it ("skip") each sample is moved
        to my nearest row and its state re-evaluated at that row's time, so the number of
        samples (the packages shared) is kept.
    hold : trust the plan only this long past its stamp (s): when the message is older,
        the neighbour is taken to stop where the plan puts it at stamp + ``hold`` (as a
        robot whose agent died stops when its plant's command watchdog fires), and every
        row 0..N is that plan with its times clamped there. None: no hold.
    force : apply ``hold`` whatever the message's age

    Returns
    -------
    PlanMessage with ``step`` = k, ``time`` = the original stamp, ``indices`` my rows and
    ``states`` (K', nx) the sender's plan at my times t_k + n dt; None when no sample falls
    on my horizon (a plan that old is stale anyway, or one stamped after my horizon's
    end, ``hold`` or not). A position-only plan (one sample) is
    returned with ``step`` = k and its state unchanged: it is held over the horizon.
    """
    offset = (now - message.time) / dt  # my step k is the sender's fractional index offset
    idx = message.indices.astype(float)
    if hold is not None and message.packages > 1 and (force or now - message.time > hold):
        if horizon + offset < idx[0]:  # stamped after my horizon's end: nothing to hold
            return None
        rows = np.arange(horizon + 1, dtype=np.int64)
        p = np.minimum(rows + offset, max(hold, 0.0) / dt)
        states = _sample(idx, np.asarray(message.states), np.minimum(p, idx[-1]))
        return PlanMessage(message.sender, int(step), float(message.time), rows, states)
    if message.packages == 1:
        rows = np.zeros(1, dtype=np.int64)
        states = np.asarray(message.states)
    else:
        # my rows, clipped to -1..N+1 before the cast: a stamp far off (1e300, or in
        # nanoseconds) puts them beyond int64, and -1 or N+1 is off my horizon all the same
        if interpolate:
            first = int(min(max(np.ceil(idx[0] - offset - 1e-9), 0.0), horizon + 1.0))
            last = int(min(max(np.floor(idx[-1] - offset + 1e-9), -1.0), float(horizon)))
            rows = np.arange(first, last + 1, dtype=np.int64)
        else:
            rows = np.unique(np.clip(np.rint(idx - offset), -1, horizon + 1).astype(np.int64))
            rows = rows[(rows >= 0) & (rows <= horizon)]
        if rows.size == 0:
            return None
        states = _sample(idx, np.asarray(message.states), rows + offset)
    return PlanMessage(message.sender, int(step), float(message.time), rows, states)


def silent_obstacle(
    message: PlanMessage,
    age: float,
    radius: float,
    v_max: float,
    cap: float,
    hold: float = 0.0,
    dt: float = 1.0,
) -> Obstacle:
    """A neighbour not heard from for ``age`` s, as a static obstacle.

    Parameters
    ----------
    message : its last plan
    age : my clock minus the plan's stamp (s)
    radius : the neighbour's radius as an obstacle: r_safety plus twice
        ``avoidance.safety_margin`` (m), so that my r_safety keep-out keeps the robots'
        distance 2 (r_safety + margin)
    v_max : the speed bound (m/s)
    cap : the most the obstacle grows beyond r_safety (m)
    hold : how far past its stamp the plan is followed (s; see ``retime``)
    dt : the plan's sampling time (s), to find the time ``hold`` on it

    Returns
    -------
    Obstacle at its last known position: where its last plan puts it at stamp + ``hold``
    (the measured state it started from when ``hold`` = 0), with radius
    ``radius`` + min(v_max * age, cap) (m), so that my r_safety keep-out keeps that
    distance from wherever it could have got to, up to ``cap`` (m).
    """
    inflation = min(max(v_max * age, 0.0), cap)
    idx = message.indices.astype(float)
    if hold > 0 and message.packages > 1:
        at = min(hold / dt, idx[-1])
        x, y = (float(v) for v in _sample(idx, np.asarray(message.states), np.array([at]))[0, :2])
    else:
        x, y = (float(v) for v in message.states[0, :2])
    return Obstacle((x, y), radius + inflation)


def coasting_stop(message: PlanMessage, radius: float, hold: float, dt: float):
    """Where a neighbour whose agent died at its plan's stamp stops, as a static obstacle.

    Its plant flies the last command (the plan's first input) until the command
    watchdog fires ``hold`` s later; that command's velocity is read from the plan's
    first two samples, and the straight line ignores the turn rate (a short coast).

    Parameters
    ----------
    message : its last plan
    radius : the neighbour's radius as an obstacle, as in ``silent_obstacle`` (m)
    hold : the plant's command watchdog (s)
    dt : the plan's sampling time (s)

    Returns
    -------
    Obstacle of ``radius`` at p_0 + hold (p_1 - p_0) / dt; None when the plan has no
    sample 1 (position sharing).
    """
    idx = message.indices
    if message.packages < 2 or idx[1] != 1:
        return None
    p0, p1 = (np.asarray(message.states[i, :2], dtype=float) for i in (0, 1))
    x, y = (float(v) for v in p0 + (hold / dt) * (p1 - p0))
    return Obstacle((x, y), radius)

"""What robots tell each other: sharing policies, plan messages and their alignment.

Each control step k a robot sends its neighbours part of its predicted state sequence
q(n|k), n = 0..N (thesis §4.5–4.6): only its current state (``position``, eq. 4.12), the
whole prediction (``full``, §4.6.1), an exponentially sampled one at n = 0, 1, R, R^2, ...
< N (``exponential``, §4.6.2) or a uniformly sampled one at n = 0, s, 2s, ... < N
(``uniform``, §5.1.1). One state is one "shared data package".

Wire format
-----------
``PlanMessage.to_bytes`` writes, little-endian and without padding:

==========  ==================  =====================  ===================================
offset      field               type                   meaning
==========  ==================  =====================  ===================================
0           magic               4 bytes                ``b"SQPM"``
4           version             u8                     format version, 1
5           nx                  u8                     state dimension, >= 2 (x, y first)
6           sender              u16                    sending robot's id
8           step                u32                    control step k the plan was made at
12          time                f64                    time of that step (s)
20          count               u16                    number of samples K, >= 1
22          indices             count x u16            prediction indices n, increasing
22 + 2K     states              count x nx x f64       q(n|k), row-major (K, nx)
==========  ==================  =====================  ===================================

The total is ``22 + 2 K + 8 K nx`` bytes (``HEADER_SIZE`` = 22). States are float64 on
purpose: two robots that compute a shared quantity from both plans must see bit-identical
numbers. ``PlanMessage.from_bytes`` rejects anything else with a one-line ``ValueError``.
"""

import struct
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np

from sqp_formation.errors import ConfigError, DimensionError, SqpFormationError
from sqp_formation.validation import (
    all_finite,
    choice,
    finite_number,
    integer,
    real_array,
    shown,
)

SHARING_KINDS = ("position", "full", "exponential", "uniform")

MAGIC = b"SQPM"
FORMAT_VERSION = 1
HEADER = struct.Struct("<4sBBHIdH")  # magic, version, nx, sender, step, time, count
HEADER_SIZE = HEADER.size  # 22 bytes

HEADING_COLUMN = 2
"""Column of the heading theta (rad) in 3-dimensional states (polar model: x, y, theta)."""

_MAX_U8, _MAX_U16, _MAX_U32 = 2**8 - 1, 2**16 - 1, 2**32 - 1
MAX_HORIZON = _MAX_U16
"""The longest horizon a message carries (its prediction indices are u16)."""


@dataclass(frozen=True)
class SharingPolicy:
    """Which predicted states a robot shares each step (thesis §4.5–4.6, §5.1.1).

    Attributes
    ----------
    kind : ``"position"`` (q(0|k) only), ``"full"`` (q(0|k) .. q(N|k)), ``"exponential"``
        (n = 0, 1, R, R^2, ... < N) or ``"uniform"`` (n = 0, s, 2s, ... < N)
    rate : exponential sampling rate R >= 2 (used by ``exponential`` only)
    stride : uniform sampling stride s >= 1 in steps (used by ``uniform`` only)
    next_step : also share n = 1, where the applied command takes the robot (the safety
        layer's guarantee needs it, ``sqp_formation.safety``); ``full``, ``exponential``
        and ``uniform`` with s = 1 share it anyway

    ``rate`` and ``stride`` are checked whatever the kind.
    """

    kind: str = "exponential"
    rate: int = 2
    stride: int = 3
    next_step: bool = False

    def __post_init__(self):
        choice("sharing", self.kind, SHARING_KINDS)
        integer("rate", self.rate, minimum=2)
        integer("stride", self.stride, minimum=1)
        if not isinstance(self.next_step, bool):
            raise ConfigError("next_step", f"expected true or false, got {self.next_step!r}")

    def indices(self, horizon: int) -> np.ndarray:
        """Prediction indices n to share for a horizon of N steps.

        Parameters
        ----------
        horizon : prediction horizon N (steps), >= 1

        Returns
        -------
        (K,) int64, strictly increasing, starting at 0. K is the number of shared data
        packages: 1 for ``position``, N + 1 for ``full``, 1 + (number of powers
        R^a < N) for ``exponential`` (6 at R = 2, N = 20; 7 at N = 40 and 60; 8 at
        N = 70) and ceil(N / s) for ``uniform``, plus n = 1 with ``next_step`` where it
        is not among them. The sampled kinds never include n = N.
        """
        indices = self._indices(horizon)
        if self.next_step and (indices.size < 2 or indices[1] != 1):
            indices = np.insert(indices, 1, 1)
        return indices

    def _indices(self, horizon: int) -> np.ndarray:
        N = integer("horizon", horizon, minimum=1)
        if N > _MAX_U16:
            raise DimensionError(f"horizon: at most {_MAX_U16} steps fit a message, got {N}")
        if self.kind == "position":
            return np.zeros(1, dtype=np.int64)
        if self.kind == "full":
            return np.arange(N + 1, dtype=np.int64)
        if self.kind == "uniform":
            return np.arange(0, N, self.stride, dtype=np.int64)
        powers = [0]
        power = 1
        while power < N:  # "the largest possible power of R less than N"
            powers.append(power)
            power *= self.rate
        return np.array(powers, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class PlanMessage:
    """Part of one robot's predicted state sequence, as sent to its neighbours.

    Attributes
    ----------
    sender : id of the sending robot, 0 .. 65535
    step : control step k at which the plan was made, 0 .. 2**32 - 1
    time : time of step k (s); informational, ``align`` works on steps
    indices : (K,) int64 prediction indices n, strictly increasing, 0 .. 65535
    states : (K, nx) float64 predicted states q(n|k) for each index, finite; nx >= 2,
        the position (x, y) first (every receiver reads it)

    Both arrays are read-only copies. Two messages are equal when every field is equal,
    the states bit for bit.
    """

    sender: int
    step: int
    time: float
    indices: np.ndarray
    states: np.ndarray

    def __post_init__(self):
        integer("sender", self.sender, minimum=0)
        if self.sender > _MAX_U16:
            raise DimensionError(f"sender: must be <= {_MAX_U16}, got {self.sender}")
        integer("step", self.step, minimum=0)
        if self.step > _MAX_U32:
            raise DimensionError(f"step: must be <= {_MAX_U32}, got {self.step}")
        object.__setattr__(self, "time", finite_number("time", self.time))

        indices = real_array(self.indices)
        if indices is None:  # a bool, a string, ...: refused, not converted
            raise DimensionError(f"indices: expected integers, got {shown(self.indices)}")
        if indices.ndim != 1 or not 1 <= indices.size <= _MAX_U16:
            raise DimensionError(
                f"indices: expected a 1-D array of 1 to {_MAX_U16} entries, "
                f"got shape {indices.shape}"
            )
        if indices.dtype.kind not in "iu":
            raise DimensionError(f"indices: expected integers, got dtype {indices.dtype}")
        indices = indices.astype(np.int64)
        if indices[0] < 0 or indices[-1] > _MAX_U16 or np.any(np.diff(indices) <= 0):
            raise DimensionError(
                f"indices: need strictly increasing values in 0..{_MAX_U16}, got {indices.tolist()}"
            )
        states = real_array(self.states)
        if states is None:  # a bool, a complex number, a string, ...: refused, not converted
            raise DimensionError(f"states: expected real numbers, got {shown(self.states)}")
        states = states.astype(np.float64)
        if states.ndim != 2 or states.shape[0] != indices.size or not 2 <= states.shape[1]:
            raise DimensionError(
                f"states: expected shape ({indices.size}, nx) with nx >= 2 (x, y first), "
                f"got {states.shape}"
            )
        if states.shape[1] > _MAX_U8:
            raise DimensionError(f"states: nx must be <= {_MAX_U8}, got {states.shape[1]}")
        if not np.all(np.isfinite(states)):
            raise DimensionError("states: must be finite")
        indices.setflags(write=False)
        states.setflags(write=False)
        object.__setattr__(self, "indices", indices)
        object.__setattr__(self, "states", states)

    def __eq__(self, other):
        if not isinstance(other, PlanMessage):
            return NotImplemented
        return (
            self.sender == other.sender
            and self.step == other.step
            and self.time == other.time
            and np.array_equal(self.indices, other.indices)
            and self.states.shape == other.states.shape
            and self.states.tobytes() == other.states.tobytes()
        )

    __hash__ = None

    @property
    def nx(self) -> int:
        """State dimension."""
        return self.states.shape[1]

    @property
    def packages(self) -> int:
        """Number of shared data packages (states) K, as counted in thesis §5.1.1."""
        return self.indices.size

    @property
    def nbytes(self) -> int:
        """Size of ``to_bytes()``: 22 + 2 K + 8 K nx bytes."""
        return HEADER_SIZE + self.packages * (2 + 8 * self.nx)

    def to_bytes(self) -> bytes:
        """Encode in the wire format of the module docstring."""
        header = HEADER.pack(
            MAGIC, FORMAT_VERSION, self.nx, self.sender, self.step, self.time, self.packages
        )
        return b"".join(
            (header, self.indices.astype("<u2").tobytes(), self.states.astype("<f8").tobytes())
        )

    @classmethod
    def from_bytes(cls, data: bytes | bytearray | memoryview) -> "PlanMessage":
        """Decode the wire format of the module docstring.

        Parameters
        ----------
        data : bytes | bytearray | memoryview
            One encoded message, exactly as ``to_bytes`` wrote it.

        Raises
        ------
        ValueError
            On a short or over-long buffer, a wrong magic or version, or contents a
            ``PlanMessage`` cannot hold (zero count or nx, unsorted indices, non-finite
            states). The message is one line starting with ``"PlanMessage: "``.
        """
        data = bytes(data)
        if len(data) < HEADER_SIZE:
            raise ValueError(
                f"PlanMessage: truncated, the header needs {HEADER_SIZE} bytes, got {len(data)}"
            )
        magic, version, nx, sender, step, time, count = HEADER.unpack_from(data)
        if magic != MAGIC:
            raise ValueError(f"PlanMessage: bad magic {magic!r}, expected {MAGIC!r}")
        if version != FORMAT_VERSION:
            raise ValueError(
                f"PlanMessage: unsupported version {version}, expected {FORMAT_VERSION}"
            )
        if nx == 0 or count == 0:
            raise ValueError(f"PlanMessage: need nx >= 1 and count >= 1, got {nx} and {count}")
        expected = HEADER_SIZE + count * (2 + 8 * nx)
        if len(data) != expected:
            problem = "truncated" if len(data) < expected else "trailing bytes"
            raise ValueError(
                f"PlanMessage: {problem}, count {count} and nx {nx} need {expected} bytes, "
                f"got {len(data)}"
            )
        indices = np.frombuffer(data, dtype="<u2", count=count, offset=HEADER_SIZE)
        states = np.frombuffer(
            data, dtype="<f8", count=count * nx, offset=HEADER_SIZE + 2 * count
        ).reshape(count, nx)
        try:
            return cls(sender, step, time, indices.astype(np.int64), states)
        except SqpFormationError as error:
            raise ValueError(f"PlanMessage: invalid contents, {error}") from None


def make_message(
    policy: SharingPolicy,
    sender: int,
    step: int,
    time: float,
    plan_states: np.ndarray,
    horizon: int,
) -> PlanMessage:
    """Sample a plan for sending.

    Parameters
    ----------
    policy : which indices to share
    sender : sending robot's id
    step : control step k of the plan
    time : time of step k (s)
    plan_states : (N+1, nx) predicted states q(0|k) .. q(N|k)
    horizon : prediction horizon N (steps)

    Returns
    -------
    PlanMessage with ``indices = policy.indices(N)`` and the matching rows (copied).
    """
    indices = _policy_indices(policy, horizon)
    plan_states = np.asarray(plan_states, dtype=np.float64)
    if plan_states.ndim != 2 or plan_states.shape[0] != horizon + 1:
        raise DimensionError(
            f"plan_states: expected shape ({horizon + 1}, nx), got {plan_states.shape}"
        )
    states = plan_states[indices]
    if not all_finite(states) or not 0 <= step <= _MAX_U32 or not 0 <= sender <= _MAX_U16:
        return PlanMessage(sender, step, time, indices, states)  # raises the precise error
    # the hot path: indices come from a validated policy, the states were just checked
    message = object.__new__(PlanMessage)
    states.setflags(write=False)
    message.__dict__.update(  # the fields as __init__ leaves them, without its checks
        sender=int(sender), step=int(step), time=float(time), indices=indices, states=states
    )
    return message


@lru_cache(maxsize=64)
def _cached_indices(kind: str, rate: int, stride: int, next_step: bool, horizon: int) -> np.ndarray:
    indices = SharingPolicy(kind, rate, stride, next_step).indices(horizon).astype(np.int64)
    indices.setflags(write=False)
    return indices


def _policy_indices(policy: SharingPolicy, horizon: int) -> np.ndarray:
    """``policy.indices(horizon)``, computed once per policy and horizon (read-only)."""
    return _cached_indices(policy.kind, policy.rate, policy.stride, policy.next_step, int(horizon))


def align(
    message: PlanMessage, receiver_step: int, horizon: int, interpolate: bool
) -> tuple[np.ndarray, np.ndarray]:
    """The sender's states at the receiver's prediction times k + n, n = 0..N.

    A sample with index i made at step s describes time s + i, which is the receiver's
    index n = i + s - k.

    - A message holding only q(0|s) (``position`` sharing) is the sender's current
      position for every predicted step (thesis eq. 4.12): constant, all valid, however
      old it is.
    - ``interpolate=False`` ("skip", the thesis): row n is valid only when a sample lands
      exactly on it.
    - ``interpolate=True``: rows strictly between two samples are linearly interpolated
      and valid; the heading (column ``HEADING_COLUMN`` when nx = 3) is interpolated along
      the shorter turn (``np.unwrap``) and expressed on the branch of the earlier sample.
      Rows before the first sample hold the first sample, rows after the last hold the
      last; these held rows are not valid.

    Invalid rows are always filled with the nearest sample in time (the earlier one on a
    tie), never NaN. Rows on a sample are that sample bit for bit, in both modes.

    Parameters
    ----------
    message : received plan
    receiver_step : the receiver's control step k
    horizon : the receiver's prediction horizon N (steps)
    interpolate : fill the rows between samples

    Returns
    -------
    states : (N+1, nx) float64, a new array
    valid : (N+1,) bool, rows backed by a sample or by interpolation between two
    """
    k, N = _step_and_horizon(receiver_step, horizon)
    states, valid = _align_samples(
        message.indices, message.step, message.states[None], k, N, interpolate
    )
    return states[0], valid[0]


def align_many(
    messages, receiver_step: int, horizon: int, interpolate: bool, columns: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``align`` for many messages at once: states (C, N+1, nx), valid (C, N+1).

    Messages sharing their step and indices (the usual case: one policy, all sent at
    k-1) are aligned in one vectorised pass. All must have the same nx.

    Parameters
    ----------
    messages : the C received plans (``PlanMessage``)
    receiver_step : the receiver's control step k
    horizon : the receiver's prediction horizon N (steps)
    interpolate : fill the rows between samples (see ``align``)
    columns : align only the first ``columns`` state columns (2: the positions, without
        heading handling); None for all nx
    """
    k, N = _step_and_horizon(receiver_step, horizon)
    messages = list(messages)
    if not messages:
        return np.zeros((0, N + 1, 2)), np.zeros((0, N + 1), dtype=bool)
    first = messages[0]
    nx = first.nx if columns is None else columns
    groups = layout_groups(messages)
    if len(groups) == 1:  # the usual case: one policy, all sent at the same step
        samples = np.array([m.states[:, :nx] for m in messages])
        return _align_samples(first.indices, first.step, samples, k, N, interpolate)
    states = np.empty((len(messages), N + 1, nx))
    valid = np.empty((len(messages), N + 1), dtype=bool)
    for rows in groups:
        first = messages[rows[0]]
        samples = np.stack([messages[c].states[:, :nx] for c in rows])
        states[rows], valid[rows] = _align_samples(
            first.indices, first.step, samples, k, N, interpolate
        )
    return states, valid


def _step_and_horizon(receiver_step, horizon) -> tuple[int, int]:
    """The receiver's step k >= 0 and horizon N >= 1 as ints, checked (``integer``)."""
    if type(receiver_step) is int and type(horizon) is int and receiver_step >= 0 and horizon >= 1:
        return receiver_step, horizon  # the hot path: plain ints in range
    return (
        integer("receiver_step", receiver_step, minimum=0),
        integer("horizon", horizon, minimum=1),
    )


def layout_groups(messages: list) -> list[list[int]]:
    """Positions of ``messages`` grouped by their step and indices (messages of one group
    align the same way), in order of first appearance; one group at once when every
    message has the first one's (``_one_group``, the usual case).

    Parameters
    ----------
    messages : the ``PlanMessage`` objects, at least one
    """
    if _one_group(messages):
        return [list(range(len(messages)))]
    groups: dict = {}
    for c, m in enumerate(messages):
        groups.setdefault((m.step, m.indices.tobytes()), []).append(c)
    return list(groups.values())


def _one_group(messages: list) -> bool:
    """Whether every message has the first one's step and indices (a policy's indices are
    one shared array, ``_policy_indices``; decoded ones are compared by value).

    Parameters
    ----------
    messages : the ``PlanMessage`` objects, at least one
    """
    first = messages[0]
    step, indices = first.step, first.indices
    key = None
    for m in messages:
        if m.step != step:
            return False
        if m.indices is not indices:
            key = indices.tobytes() if key is None else key
            if m.indices.tobytes() != key:
                return False
    return True


STACKED_FROM = 16
"""Receivers read a ``MessageBatch`` of at least this many messages through its stacked
arrays (``shared_batch``); a smaller one, and any other sequence, message by message. Below
about 10 messages that costs less than the arrays' per-call overhead, and stacking for one
receiver alone costs more than it saves (docs/benchmarks.md)."""


class MessageBatch(tuple):
    """One step's received messages: a tuple of ``PlanMessage``, with the arrays every
    receiver reads stacked once.

    A simulator stepping many robots in one process hands each of them the same messages;
    each robot would read every message in Python (to cull them by distance, and in the
    safety layer). A batch stacks, on first use and then for all of them:

    - ``senders`` (C,): the sender ids;
    - ``positions`` (C, 2): each message's first sample (x, y) (m);
    - ``position_samples`` (C, K, 2): every sample's position, when all messages share one
      layout (the same step and indices, ``layout_groups``); else None.

    The arrays are read-only copies of the messages' values, so a computation on them gives
    the same bits as one on the messages. Whatever takes messages takes any sequence of
    ``PlanMessage``; a batch is worth building where several receivers share it.

    Parameters
    ----------
    messages : the ``PlanMessage`` objects received this step, in the order received
    """

    def __new__(cls, messages: Iterable["PlanMessage"] = ()):
        return super().__new__(cls, messages)

    @cached_property
    def senders(self) -> np.ndarray:
        """(C,) int64 sender ids."""
        return _read_only(np.fromiter((m.sender for m in self), np.int64, len(self)))

    @cached_property
    def positions(self) -> np.ndarray:
        """(C, 2) each message's first sample (x, y) (m)."""
        first = [m.states[0, :2] for m in self]
        return _read_only(np.array(first) if first else np.zeros((0, 2)))

    @cached_property
    def one_layout(self) -> bool:
        """Whether every message has the first one's step and indices (True when empty)."""
        return not self or _one_group(list(self))

    @cached_property
    def position_samples(self) -> np.ndarray | None:
        """(C, K, 2) every sample's position (m) when ``one_layout`` and C > 0, else None."""
        if not self or not self.one_layout:
            return None
        return _read_only(sample_positions(self))


def shared_batch(messages) -> MessageBatch | None:
    """``messages`` if it is a ``MessageBatch`` worth reading through its stacked arrays
    (``STACKED_FROM`` messages or more), else None: read them message by message."""
    if isinstance(messages, MessageBatch) and len(messages) >= STACKED_FROM:
        return messages
    return None


def sample_positions(messages) -> np.ndarray:
    """(C, K, 2) the positions of every sample of ``messages``, C >= 1 sharing one layout
    (m); the positions only, so messages of another nx stack together too."""
    return np.array([m.states[:, :2] for m in messages])


def _read_only(array: np.ndarray) -> np.ndarray:
    """``array``, made read-only."""
    array.flags.writeable = False
    return array


@lru_cache(maxsize=256)
def _alignment_plan(indices: bytes, shift: int, N: int, interpolate: bool):
    """Index and weight arrays of ``_align_samples`` (they depend on no state values)."""
    idx = np.frombuffer(indices, dtype=np.int64)
    count = idx.size
    n = np.arange(N + 1)
    t = idx + shift  # receiver index of each sample, increasing
    after = np.searchsorted(t, n, side="left")  # first sample at or after n
    later = np.minimum(after, count - 1)
    earlier = np.maximum(after - 1, 0)
    exact = t[later] == n
    use_later = (after == 0) | ((after < count) & (t[later] - n < n - t[earlier]))
    nearest = np.where(use_later, later, earlier)
    between = np.zeros(N + 1, dtype=bool)
    left = np.zeros(0, dtype=int)
    weight = np.zeros((1, 0, 1))
    if interpolate and count > 1:
        between = (n > t[0]) & (n < t[-1]) & ~exact
        left = np.clip(np.searchsorted(t, n, side="right") - 1, 0, count - 2)[between]
        weight = ((n[between] - t[left]) / (t[left + 1] - t[left]))[None, :, None]
    valid = (exact | between)[None]
    return nearest, valid, between, left, left + 1, 1.0 - weight, weight


def _align_samples(indices, sent_step, samples, k, N, interpolate):
    """Vectorised core of ``align``: samples (C, K, nx) sharing indices and step; new
    arrays states (C, N+1, nx) and valid (C, N+1)."""
    C = samples.shape[0]
    if indices.size == 1 and indices[0] == 0:
        return np.repeat(samples, N + 1, axis=1), np.ones((C, N + 1), dtype=bool)
    nearest, valid, between, left, right, keep, weight = _alignment_plan(
        np.asarray(indices, dtype=np.int64).tobytes(), int(sent_step - k), N, bool(interpolate)
    )
    states = samples[:, nearest]
    valid = valid.repeat(C, axis=0)
    if left.size == 0:
        return states, valid
    values = samples
    if samples.shape[2] == 3:
        heading = samples[:, :, HEADING_COLUMN]
        values = samples.copy()
        values[:, :, HEADING_COLUMN] = np.unwrap(heading, axis=1)
        branch = heading - values[:, :, HEADING_COLUMN]  # multiples of 2 pi
    interpolated = values[:, left] * keep + values[:, right] * weight
    if samples.shape[2] == 3:
        interpolated[:, :, HEADING_COLUMN] += branch[:, left]
    states[:, between] = interpolated
    return states, valid

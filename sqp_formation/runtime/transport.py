"""The transport interface and the in-process implementation on a virtual clock.

A transport moves byte payloads between key expressions ``sqp/<swarm>/<kind>/<robot>``
(``wire.topic``) and keeps, per key, only the latest message (latest-only subscribers).
Faults (``faults.FaultConfig``) are injected where messages arrive.
"""

import threading
from collections import defaultdict
from typing import Protocol

from sqp_formation.runtime.faults import FaultConfig, LinkFaults

MAX_IN_FLIGHT = 256  # delayed messages held per key before the oldest are forgotten


class Transport(Protocol):
    """What an agent, the world or a plant bridge needs from the middleware.

    A protocol: implementations define their own constructors (no ``args``, ``kwargs``).
    """

    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` on ``key``."""

    def latest(self, key: str) -> tuple[bytes, float] | None:
        """The latest payload delivered on ``key`` and its delivery time (s), or None."""

    def subscribe(self, key_expr: str) -> None:
        """Receive messages on every key matching ``key_expr`` (``*``: one segment,
        ``**``: the rest), keeping the latest per key."""

    def now(self) -> float:
        """This transport's clock (s)."""

    def close(self) -> None:
        """Release every resource; idempotent."""


def key_matches(expr: str, key: str) -> bool:
    """Whether ``key`` matches the key expression ``expr`` (``*`` and ``**`` wildcards)."""
    e, k = expr.split("/"), key.split("/")
    for i, part in enumerate(e):
        if part == "**":
            return True
        if i >= len(k) or (part != "*" and part != k[i]):
            return False
    return len(e) == len(k)


class Inbox:
    """Receive side of one endpoint: fault injection, delayed delivery, latest per key.

    Parameters
    ----------
    receiver : the endpoint's name (part of every link's fault seed)
    faults : what happens to arriving messages (``FaultConfig``); none by default

    ``push`` may be called from another thread (a Zenoh callback); it only draws the fault
    and appends. ``latest`` moves what is due into the latest-only slots.

    Attributes
    ----------
    arrived, delivered : per key, messages that reached this endpoint and those that got
        through the injected faults (counted at arrival; a delayed one is counted as
        delivered when it arrives, even if the run ends before it is due)
    """

    def __init__(self, receiver: str, faults: FaultConfig | None = None):
        self._faults = LinkFaults(faults or FaultConfig(), receiver)
        self._lock = threading.Lock()
        self._pending: dict[str, list[tuple[float, int, bytes]]] = defaultdict(list)
        self._latest: dict[str, tuple[bytes, float, float]] = {}  # payload, due, sequence
        self._seq = 0
        self.arrived: dict[str, int] = defaultdict(int)
        self.delivered: dict[str, int] = defaultdict(int)

    def push(self, key: str, payload: bytes, now: float) -> None:
        """A message ``payload`` arrived on ``key`` at ``now`` (s)."""
        with self._lock:
            self.arrived[key] += 1
            delay = self._faults.delivery_delay(key)
            if delay is None:
                return
            self.delivered[key] += 1
            self._seq += 1
            pending = self._pending[key]
            pending.append((now + delay, self._seq, payload))
            if len(pending) > MAX_IN_FLIGHT:
                pending.sort()
                del pending[0]

    def latest(self, key: str, now: float) -> tuple[bytes, float] | None:
        """The latest message due on ``key`` by ``now``: payload and delivery time (s)."""
        with self._lock:
            pending = self._pending.get(key)
            if pending:
                due = [p for p in pending if p[0] <= now]
                if due:
                    last = max(due)  # the one delivered last (jitter may reorder them)
                    current = self._latest.get(key)
                    if current is None or (last[0], last[1]) > (current[1], current[2]):
                        self._latest[key] = (last[2], last[0], last[1])
                    pending[:] = [p for p in pending if p[0] > now]
            got = self._latest.get(key)
        return None if got is None else (got[0], got[1])

    def counts(self) -> tuple[dict[str, int], dict[str, int]]:
        """Copies of (arrived, delivered) per key."""
        with self._lock:
            return dict(self.arrived), dict(self.delivered)


class InProcessNetwork:
    """Endpoints in one process sharing one clock.

    Parameters
    ----------
    start : initial time of the virtual clock (s)
    clock : ``f() -> seconds`` to use instead of the virtual clock (e.g. ``time.monotonic``,
        to run the real-time loop ``Agent.run`` in one process); ``advance`` is then refused
    """

    def __init__(self, start: float = 0.0, clock=None):
        self._time = float(start)
        self._clock = clock
        self._endpoints: list[InProcessTransport] = []

    @property
    def time(self) -> float:
        """The network's clock (s)."""
        return self._clock() if self._clock is not None else self._time

    def endpoint(self, name: str, faults: FaultConfig | None = None) -> "InProcessTransport":
        """A new transport named ``name`` (the receiver name its fault streams are seeded by)
        whose arriving messages suffer ``faults`` (none by default)."""
        t = InProcessTransport(self, name, faults)
        self._endpoints.append(t)
        return t

    def advance(self, to: float) -> None:
        """Set the virtual clock to ``to`` (s); it never goes back."""
        if self._clock is not None:
            raise ValueError("time: this network runs on an external clock")
        if to < self._time:
            raise ValueError(f"time: the virtual clock cannot go back from {self._time} to {to}")
        self._time = float(to)

    def _deliver(self, key: str, payload: bytes) -> None:
        for t in self._endpoints:
            if not t.closed and any(key_matches(e, key) for e in t.subscriptions):
                t.inbox.push(key, payload, self.time)


class InProcessTransport:
    """One endpoint of an ``InProcessNetwork``; satisfies ``Transport``.

    Parameters
    ----------
    network : the network it belongs to (and whose clock it reads)
    name : the endpoint's name, the receiver name of its fault streams
    faults : what happens to the messages arriving here (``FaultConfig``), or None
    """

    def __init__(self, network: InProcessNetwork, name: str, faults: FaultConfig | None):
        self.network = network
        self.name = name
        self.inbox = Inbox(name, faults)
        self.subscriptions: list[str] = []
        self.closed = False

    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` on ``key`` to every endpoint subscribed to it."""
        if not self.closed:
            self.network._deliver(key, bytes(payload))

    def latest(self, key: str) -> tuple[bytes, float] | None:
        """The latest payload due on ``key`` and its delivery time (s), or None."""
        return self.inbox.latest(key, self.network.time)

    def subscribe(self, key_expr: str) -> None:
        """Receive messages on every key matching ``key_expr``."""
        self.subscriptions.append(key_expr)

    def now(self) -> float:
        """The network's clock (s)."""
        return self.network.time

    def close(self) -> None:
        """Stop sending and receiving; idempotent."""
        self.closed = True

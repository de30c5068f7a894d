"""The Zenoh transport (eclipse-zenoh 1.x): the only module of the package importing zenoh.

Every process opens one peer-mode session with multicast scouting off and one listen
endpoint (``tcp/127.0.0.1:0`` by default: a free port, announced by gossip), connects to
the others or to a hub, and lets gossip build the full mesh. Each subscribed key keeps only
its latest message (``transport.Inbox``, after the injected receive-side faults; Zenoh's
TCP links never lose one). Liveliness tokens ``sqp/<swarm>/alive/<name>`` tell who is up;
control messages travel on ``sqp/<swarm>/ctl/<name>`` (``start``: the run's t0; ``stop``).

An open session with a Python callback keeps its process alive: ``close`` (idempotent)
must run in ``finally``; the class is a context manager.

Every call into zenoh is made with SIGINT held (``sigint.held``): the threads zenoh starts
then (its runtimes' workers when the session opens, one thread per Python callback when a
subscriber is declared, more as links come up) inherit the block, so a Ctrl-C never lands
in one of them while OSQP solves in the main thread (``sqp_formation.sigint``). A press
during the opening (at most ``connect_timeout``) waits for it.
"""

import json
import re
import threading
import time
from collections.abc import Callable, Iterable

import zenoh

from sqp_formation import sigint
from sqp_formation.errors import ConfigError
from sqp_formation.runtime.faults import FaultConfig
from sqp_formation.runtime.transport import Inbox

DEFAULT_LISTEN = "tcp/127.0.0.1:0"
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|ws|unixsock-stream)/[^\s/]+(:\d+)?$")


def alive_key(swarm: str, name: str) -> str:
    """Liveliness key ``sqp/<swarm>/alive/<name>``.

    Parameters
    ----------
    swarm : swarm name
    name : process name, e.g. ``world`` or ``agent/3``
    """
    return f"sqp/{swarm}/alive/{name}"


def control_key(swarm: str, name: str) -> str:
    """Control key ``sqp/<swarm>/ctl/<name>`` (``start``, ``stop``).

    Parameters
    ----------
    swarm : swarm name
    name : control message name
    """
    return f"sqp/{swarm}/ctl/{name}"


def check_endpoint(field: str, endpoint: str) -> str:
    """``endpoint`` if it looks like a Zenoh locator ``proto/host:port``, else a ConfigError.

    Parameters
    ----------
    field : option name for the error message
    endpoint : e.g. ``tcp/127.0.0.1:7447``
    """
    if not isinstance(endpoint, str) or not _ENDPOINT.match(endpoint):
        raise ConfigError(field, f"expected an endpoint like tcp/127.0.0.1:7447, got {endpoint!r}")
    return endpoint


def make_config(
    listen: Iterable[str],
    connect: Iterable[str],
    connect_timeout: float = 3.0,
    lease_ms: int = 1000,
) -> zenoh.Config:
    """A peer-mode session configuration: loopback or given endpoints, no multicast.

    Parameters
    ----------
    listen : listen endpoints
    connect : endpoints to connect to (peers or a hub); failing to reach them is an error
    connect_timeout : how long to try the connect endpoints at start (s)
    lease_ms : link lease (ms): a frozen peer is dropped after about this long
    """
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if connect:
        c.insert_json5("connect/timeout_ms", str(int(1000 * connect_timeout)))
        c.insert_json5("connect/exit_on_failure", "true")
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "true")
    c.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return c


class ZenohTransport:
    """A ``Transport`` over one Zenoh session.

    Parameters
    ----------
    name : this endpoint's name (the receiver name of its fault streams)
    listen : listen endpoints; one free loopback port by default
    connect : endpoints of peers or of a hub to connect to
    faults : receive-side faults (``FaultConfig``); none by default
    clock : the clock (s), ``time.monotonic`` by default (it agrees between processes on
        one machine; across machines use a synchronised clock such as ``time.time``)
    connect_timeout : how long to try ``connect`` (s) before the one-line ``ConfigError``
    """

    def __init__(
        self,
        name: str,
        listen: Iterable[str] | None = None,
        connect: Iterable[str] = (),
        faults: FaultConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        connect_timeout: float = 3.0,
    ):
        listen = [check_endpoint("listen", e) for e in (listen or [DEFAULT_LISTEN])]
        connect = [check_endpoint("connect", e) for e in connect]
        self.name = name
        self._clock = clock
        self.inbox = Inbox(name, faults)
        self._lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list = []
        self._tokens: list = []
        self._alive: set[str] = set()
        self._alive_sub = None
        self._closed = False
        try:
            with sigint.held():
                self.session = zenoh.open(make_config(listen, connect, connect_timeout))
        except zenoh.ZError as err:
            where = ", ".join(connect) if connect else ", ".join(listen)
            reason = str(err).split(" at ")[0].splitlines()[0]
            field = "connect" if connect else "listen"
            raise ConfigError(field, f"cannot open a Zenoh session on {where}: {reason}") from None

    # -- Transport ---------------------------------------------------------------------
    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` on ``key`` (a publisher per key, declared on first use)."""
        with sigint.held():
            with self._lock:
                if self._closed:
                    return
                pub = self._publishers.get(key)
                if pub is None:
                    pub = self._publishers[key] = self.session.declare_publisher(key)
            pub.put(bytes(payload))

    def latest(self, key: str) -> tuple[bytes, float] | None:
        """The latest payload delivered on ``key`` and its delivery time (s), or None."""
        return self.inbox.latest(key, self._clock())

    def subscribe(self, key_expr: str) -> None:
        """Receive every key matching ``key_expr``, keeping the latest per key."""
        with sigint.held(), self._lock:
            if self._closed:
                return
            self._subscribers.append(self.session.declare_subscriber(key_expr, self._on_sample))

    def _on_sample(self, sample) -> None:  # Zenoh's thread: keep it tiny
        self.inbox.push(str(sample.key_expr), sample.payload.to_bytes(), self._clock())

    def now(self) -> float:
        """This transport's clock (s)."""
        return self._clock()

    # -- liveliness and mesh -----------------------------------------------------------
    def declare_alive(self, key: str) -> None:
        """Declare the liveliness token ``key`` (gone when this session closes or dies)."""
        with sigint.held(), self._lock:
            self._tokens.append(self.session.liveliness().declare_token(key))

    def _watch(self) -> None:
        with sigint.held(), self._lock:
            if self._alive_sub is None and not self._closed:
                self._alive_sub = self.session.liveliness().declare_subscriber(
                    "sqp/**", self._on_alive, history=True
                )

    def _on_alive(self, sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._alive.discard(key)
            else:
                self._alive.add(key)

    def alive(self) -> set[str]:
        """Liveliness keys currently declared anywhere in the mesh."""
        self._watch()
        with self._lock:
            return set(self._alive)

    def wait_alive(self, keys: Iterable[str], timeout: float, stop=None) -> bool:
        """Wait until every liveliness key of ``keys`` is declared; False after ``timeout``
        (s) or once the event ``stop`` is set."""
        keys = set(keys)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if keys <= self.alive():
                return True
            if stop is not None and stop.is_set():
                return False
            time.sleep(0.02)
        return keys <= self.alive()

    def peers(self) -> int:
        """Number of Zenoh peers this session is directly connected to."""
        with sigint.held(), self._lock:
            if self._closed:
                return 0
            return len(list(self.session.info.peers_zid()))

    def wait_peers(self, count: int, timeout: float, stop=None) -> bool:
        """Wait until at least ``count`` peers are connected directly; False after
        ``timeout`` (s) or once the event ``stop`` is set."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.peers() >= count:
                return True
            if stop is not None and stop.is_set():
                return False
            time.sleep(0.02)
        return self.peers() >= count

    # -- shutdown ----------------------------------------------------------------------
    def close(self) -> None:
        """Undeclare everything and close the session; idempotent. A Ctrl-C meanwhile
        waits until the session is closed."""
        with sigint.held():
            with self._lock:
                if self._closed:
                    return
                self._closed = True
                entities = [*self._tokens, *self._subscribers, *self._publishers.values()]
                if self._alive_sub is not None:
                    entities.append(self._alive_sub)
            for e in entities:
                try:
                    e.undeclare()
                except Exception:  # the session may be failing already; close it anyway
                    pass
            self.session.close()

    def __enter__(self) -> "ZenohTransport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

"""The one module that imports cflib (GPLv3; the optional extra ``sqp-formation[crazyflie]``).

``CrazyflieSwarm`` connects the drones of a swarm file in parallel (cflib's ``Swarm`` with a
``CachedCfFactory``, under a timeout cflib's own ``open_link`` lacks), streams one log block
per drone (``stateEstimate.x/y/z``, ``stateEstimate.yaw`` in degrees and
``stateEstimate.vx/vy``, every 20 ms by default; ``pm.vbat`` in a second block every
100 ms) and sends what ``sqp_formation.crazyflie.flight`` decides: velocity-world setpoints
(m/s, yaw rate in degrees/s), notify-setpoint-stop, high-level take-off, land and stop. It
implements the plant interface ``flight.Plant``; it makes no decision itself.

cflib's threads (each drone's packet handler, its link driver's, its latency pings) and
the adapter's own are started with SIGINT blocked (``sqp_formation.sigint``): the drones
are built within ``sigint.held`` and connected and closed from threads started deaf, so a
Ctrl-C goes to the main thread, never to OSQP's handler while it solves there.
"""

import logging
import math
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import cflib.crtp
from cflib.crazyflie.log import LogConfig
from cflib.crazyflie.swarm import CachedCfFactory, Swarm

from sqp_formation import sigint
from sqp_formation.crazyflie.errors import ConnectError
from sqp_formation.crazyflie.swarm_file import CrazyflieEntry

log = logging.getLogger(__name__)

LOG_VARIABLES = (
    "stateEstimate.x",
    "stateEstimate.y",
    "stateEstimate.z",
    "stateEstimate.yaw",
    "stateEstimate.vx",
    "stateEstimate.vy",
)
BATTERY_VARIABLES = ("pm.vbat",)
BATTERY_PERIOD_MS = 100
_drivers_lock = threading.Lock()
_drivers_ready = False


def init_drivers() -> None:
    """cflib's link drivers, initialised once per process (cflib appends on every call)."""
    global _drivers_ready
    with _drivers_lock:
        if not _drivers_ready:
            cflib.crtp.init_drivers()
            _drivers_ready = True


def _first_line(err: Exception) -> str:
    """The informative line of a cflib error message (its ``Exception:...`` line if any)."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    cause = next((line for line in lines if line.startswith("Exception:")), None)
    if cause is not None:
        return cause.removeprefix("Exception:").strip()
    return lines[0] if lines else type(err).__name__


class _Prebuilt:
    """A ``Swarm`` factory handing out the ``SyncCrazyflie`` objects already built (by
    ``CachedCfFactory``), so that the adapter keeps a handle on each."""

    def __init__(self, scfs: dict):
        self.scfs = scfs

    def construct(self, uri: str):
        return self.scfs[uri]


class DroneLink:
    """One connected drone: its latest logged state and what was sent to it.

    Parameters
    ----------
    entry : its swarm file entry
    scf : cflib's ``SyncCrazyflie`` for it
    """

    def __init__(self, entry: CrazyflieEntry, scf):
        self.entry = entry
        self.scf = scf
        self.cf = scf.cf
        self._lock = threading.Lock()
        self._latest: tuple[float, ...] | None = None  # x, y, z, yaw_deg, vbat, stamp, vx, vy
        self._vbat: float | None = None
        self.log_packets = 0
        self.first_log: float | None = None
        self.lost_reason: str | None = None
        self.history: list[tuple[float, float, float, float, float]] = []  # t, x, y, z, yaw
        self.logconf: LogConfig | None = None
        self.battery_conf: LogConfig | None = None
        self.cf.connection_lost.add_callback(self._connection_lost)

    def _connection_lost(self, uri, message) -> None:
        self.lost_reason = str(message).splitlines()[0] if message else "connection lost"

    def _on_battery(self, timestamp, data, logconf) -> None:
        with self._lock:
            self._vbat = float(data["pm.vbat"])

    def _on_log(self, timestamp, data, logconf) -> None:
        now = time.monotonic()
        with self._lock:
            if self._vbat is None:  # not before the battery is known: pre-flight needs it
                return
            row = (
                float(data["stateEstimate.x"]),
                float(data["stateEstimate.y"]),
                float(data["stateEstimate.z"]),
                float(data["stateEstimate.yaw"]),
                self._vbat,
                now,
                float(data["stateEstimate.vx"]),
                float(data["stateEstimate.vy"]),
            )
            self._latest = row
            self.log_packets += 1
            if self.first_log is None:
                self.first_log = now
            self.history.append((now, row[0], row[1], row[2], row[3]))

    def latest(self) -> tuple[float, ...] | None:
        """(x, y, z (m), yaw (deg), vbat (V), stamp (monotonic s), vx, vy (m/s)) of the newest
        log packet (vbat from the newest battery packet)."""
        with self._lock:
            return self._latest

    def log_since(self, start: float) -> list[tuple[float, ...]]:
        """Logged (t, x, y, z, yaw_deg) rows received at or after ``start`` (monotonic s)."""
        with self._lock:
            return [r for r in self.history if r[0] >= start]


class CrazyflieSwarm:
    """The drones of a swarm file over cflib; implements ``flight.Plant``.

    Parameters
    ----------
    entries : swarm file entries, in the order the drones are indexed here
    cache_dir : directory of cflib's TOC cache (``CachedCfFactory``); None: no cache
    log_period_ms : period of the state log block (ms, a multiple of 10; 20 = 50 Hz)
    """

    def __init__(
        self,
        entries: Sequence[CrazyflieEntry],
        cache_dir: str | Path | None = None,
        log_period_ms: int = 20,
    ):
        self.entries = list(entries)
        self.names = [e.name for e in self.entries]
        self.log_period_ms = int(log_period_ms)
        cache = None if cache_dir is None else str(cache_dir)
        if cache is not None:
            Path(cache).mkdir(parents=True, exist_ok=True)
        with sigint.held():  # a Crazyflie starts its packet handler's thread as it is built
            init_drivers()
            factory = CachedCfFactory(rw_cache=cache)
            scfs = {e.uri: factory.construct(e.uri) for e in self.entries}
            self._swarm = Swarm(list(scfs), factory=_Prebuilt(scfs))
        self.links = [DroneLink(e, scfs[e.uri]) for e in self.entries]
        self._connected: list[bool] = [False] * len(self.entries)

    # -- connection ---------------------------------------------------------------------
    def connect(self, timeout: float = 5.0) -> None:
        """Open every link in parallel and wait for the parameters, within ``timeout`` (s).

        Raises ``ConnectError`` naming every drone that failed or did not answer; the links
        that did open are closed again.
        """
        errors: dict[str, str] = {}

        def open_one(scf):
            link = self._link_of(scf)
            try:
                scf.open_link()
            except Exception as err:  # cflib raises a bare Exception with its message
                errors[link.entry.name] = _first_line(err)

        runner = threading.Thread(
            target=self._swarm.parallel, args=(open_one,), name="cf-connect", daemon=True
        )
        # its per-drone threads inherit daemon (a silent peer cannot hang us) and the block
        sigint.start_deaf(runner)
        deadline = time.monotonic() + timeout
        runner.join(timeout)
        while time.monotonic() < deadline and not all(
            link.scf.is_params_updated() or link.entry.name in errors for link in self.links
        ):
            time.sleep(0.01)
        problems = []
        for i, link in enumerate(self.links):
            if link.entry.name in errors:
                problems.append(f"{link.entry.name} ({link.entry.uri}): {errors[link.entry.name]}")
            elif not link.scf.is_link_open() or not link.scf.is_params_updated():
                problems.append(
                    f"{link.entry.name} ({link.entry.uri}): no answer within {timeout:g} s"
                )
            else:
                self._connected[i] = True
        if problems:
            self.close(timeout=3.0, force_all=True)
            raise ConnectError("could not connect " + "; ".join(problems))

    def _link_of(self, scf) -> DroneLink:
        return next(link for link in self.links if link.scf is scf)

    def start_logging(self) -> None:
        """Start the state log block on every drone (``LOG_VARIABLES``, ``log_period_ms``)
        and the battery block (``BATTERY_VARIABLES``, ``BATTERY_PERIOD_MS``)."""
        for link in self.links:
            battery = LogConfig(name="sqp_battery", period_in_ms=BATTERY_PERIOD_MS)
            for name in BATTERY_VARIABLES:
                battery.add_variable(name, "float")
            link.cf.log.add_config(battery)
            if not battery.valid:
                raise ConnectError(
                    f"{link.entry.name}: the log block {BATTERY_VARIABLES} is invalid"
                )
            battery.data_received_cb.add_callback(link._on_battery)
            battery.start()
            link.battery_conf = battery
            conf = LogConfig(name="sqp_state", period_in_ms=self.log_period_ms)
            for name in LOG_VARIABLES:
                conf.add_variable(name, "float")
            link.cf.log.add_config(conf)
            if not conf.valid:
                raise ConnectError(f"{link.entry.name}: the log block {LOG_VARIABLES} is invalid")
            conf.data_received_cb.add_callback(link._on_log)
            conf.start()
            link.logconf = conf

    def reset_estimators(self) -> list[str]:
        """Write ``initial_position`` / ``initial_yaw_deg`` to the Kalman filter of the drones
        that have one and reset it. Returns the names of those drones."""
        done = []
        for link in self.links:
            e = link.entry
            if e.initial_position is None:
                continue
            p = link.cf.param
            p.set_value("kalman.initialX", e.initial_position[0])
            p.set_value("kalman.initialY", e.initial_position[1])
            p.set_value("kalman.initialZ", e.initial_position[2])
            p.set_value("kalman.initialYaw", math.radians(e.initial_yaw_deg))
            p.set_value("kalman.resetEstimation", 1)
            p.set_value("kalman.resetEstimation", 0)
            done.append(e.name)
        return done

    # -- plant interface (flight.Plant) ---------------------------------------------------
    def __len__(self) -> int:
        return len(self.links)

    def state(self, i: int) -> tuple[float, ...] | None:
        """Newest logged state of drone ``i``: x, y, z (m), yaw (deg), vbat (V), stamp (s),
        vx, vy (m/s)."""
        return self.links[i].latest()

    def lost(self, i: int) -> str | None:
        """Why cflib reported drone ``i``'s link lost, or None."""
        return self.links[i].lost_reason

    def send_velocity(self, i: int, vx: float, vy: float, vz: float, yaw_rate_deg: float):
        """Velocity-world setpoint of drone ``i``: ``vx``, ``vy``, ``vz`` in m/s in the world
        frame, ``yaw_rate_deg`` in degrees/s."""
        self.links[i].cf.commander.send_velocity_world_setpoint(vx, vy, vz, yaw_rate_deg)

    def notify_stop(self, i: int) -> None:
        """Hand drone ``i`` back to the high-level commander (notify-setpoint-stop)."""
        self.links[i].cf.commander.send_notify_setpoint_stop()

    def takeoff(self, i: int, height: float, duration: float) -> None:
        """High-level take-off of drone ``i`` to ``height`` (m) in ``duration`` (s), keeping
        the yaw."""
        self.links[i].cf.high_level_commander.takeoff(height, duration, yaw=None)

    def land(self, i: int, duration: float) -> None:
        """High-level landing of drone ``i`` in ``duration`` (s), keeping the yaw."""
        self.links[i].cf.high_level_commander.land(0.0, duration, yaw=None)

    def stop(self, i: int) -> None:
        """Emergency stop of drone ``i``: high-level stop and the stop setpoint (motors off)."""
        cf = self.links[i].cf
        cf.high_level_commander.stop()
        cf.commander.send_stop_setpoint()

    def log_packets(self, i: int) -> int:
        """Log packets received from drone ``i`` so far."""
        return self.links[i].log_packets

    def log_since(self, i: int, start: float) -> list[tuple[float, ...]]:
        """Drone ``i``'s logged (t, x, y, z, yaw_deg) from ``start`` (monotonic s) on."""
        return self.links[i].log_since(start)

    # -- closing ------------------------------------------------------------------------
    def close(self, timeout: float = 3.0, force_all: bool = False) -> None:
        """Close every open link in parallel (each takes about 1 s in cflib's UDP driver);
        gives up waiting after ``timeout`` (s); ``force_all`` closes the links that never
        opened too. cflib sends a zero setpoint on closing, so close only drones that are
        on the floor."""
        threads = []
        for i, link in enumerate(self.links):
            if not (self._connected[i] or force_all):
                continue
            self._connected[i] = False

            def close_one(link=link):
                try:
                    # cflib's latency pings run on their own thread; stopped only by the
                    # disconnect that follows the socket's close, a ping can hit the closed
                    # socket, whose error callback then joins the ping thread from itself
                    stats = getattr(link.cf, "link_statistics", None)
                    if stats is not None:
                        stats.stop()
                    if link.logconf is not None:
                        link.logconf.data_received_cb.remove_callback(link._on_log)
                    if link.scf.is_link_open():
                        link.scf.close_link()
                    else:
                        link.cf.close_link()
                except Exception as err:  # closing must not raise over the real error
                    log.warning("%s: closing the link failed: %s", link.entry.name, err)

            t = threading.Thread(target=close_one, name=f"cf-close-{link.entry.name}", daemon=True)
            threads.append(sigint.start_deaf(t))
        deadline = time.monotonic() + timeout
        for t in threads:
            t.join(max(deadline - time.monotonic(), 0.0))

"""Flying the runtime's agents with Crazyflies as the plant: pre-flight, take-off, the
control loop, the setpoint stream and the safety rules. No cflib here: the drones are
reached through a ``Plant`` (``cflib_adapter.CrazyflieSwarm`` implements it).

Threads. The main thread runs the control loop: every period it reads the newest logged
state of each drone, publishes it to its agent (``runtime.Agent``, over an in-process
transport whose clock is the wall clock since take-off) and steps the agents. One
commander thread owns every packet sent in flight: it re-sends each drone's latest
command as a velocity-world setpoint at ``setpoint_rate`` (so the firmware's 500 ms
watchdog never fires), and it is the one that sends land or stop when asked. A signal
only sets a request and wakes it (from a watcher thread: the main thread's signal
handler only records the signal, see ``Flight.signals``), so a Ctrl-C reaches every
drone within a setpoint period at most, whatever the main thread is doing. Every thread but
the main one blocks SIGINT (``sqp_formation.sigint.start_deaf``): a Ctrl-C taken by another
thread while an agent's OSQP solves in the main thread would meet OSQP's handler instead.

Safety rules.

* Landing (notify-setpoint-stop, then high-level land) for every drone at the goal, at the
  time limit, on Ctrl-C (SIGINT) or SIGTERM, and on any exception of the loop.
* Emergency stop (high-level stop and the stop setpoint: motors off) on a second Ctrl-C,
  or on the first one with ``estop_on_interrupt``.
* A drone whose newest state is older than ``max_state_age`` (or whose link cflib reports
  lost) is lost: it gets no more setpoints (it is sent land, in case it still hears) and is
  left to its firmware, which levels it out 500 ms after its last setpoint and cuts its
  motors after 2 s. The others keep flying for ``keep_clear`` s with the lost drone as an
  obstacle covering everywhere it can drift to in that time (its last measured position,
  its last setpoint velocity for the watchdog's 500 ms plus one lag time constant), then
  every drone lands.
"""

import json
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from sqp_formation import sigint
from sqp_formation.crazyflie.errors import PreflightError
from sqp_formation.crazyflie.units import (
    command_to_world_velocity,
    yaw_rate_to_firmware,
    yaw_to_theta,
)
from sqp_formation.errors import ConfigError
from sqp_formation.obstacles import Obstacle
from sqp_formation.runtime.wire import CommandMessage, StateMessage, topic

log = logging.getLogger(__name__)

FIRMWARE_LEVEL_AFTER = 0.5  # s without a setpoint: the firmware levels out
FIRMWARE_MOTORS_OFF_AFTER = 2.0  # s without a setpoint: motors off
MAX_HEIGHT = 3.0
"""Highest flight height accepted (m): the Crazyflie flies indoors, where its positioning
(Flow deck, Lighthouse, motion capture) works, and an indoor arena's ceiling is a few
metres up. A larger ``height`` is a slip of units (1e9, or centimetres given as metres) that
the take-off would fly into the ceiling; a taller hall raises this constant."""


class Plant(Protocol):
    """What the flight needs from the drones (``cflib_adapter.CrazyflieSwarm``); drones are
    numbered 0..M-1 and named by ``names``. A protocol: never instantiated, so its
    ``args`` and ``kwargs`` are none."""

    names: list[str]

    def __len__(self) -> int:
        """Number of drones."""

    def state(self, i: int) -> tuple[float, ...] | None:
        """Newest state of drone ``i``: x, y, z (m), yaw (deg), vbat (V), stamp (monotonic s),
        vx, vy (m/s)."""

    def lost(self, i: int) -> str | None:
        """Why the link reported drone ``i`` lost, or None."""

    def send_velocity(self, i: int, vx: float, vy: float, vz: float, yaw_rate_deg: float):
        """Velocity-world setpoint of drone ``i``: ``vx``, ``vy``, ``vz`` (m/s) and
        ``yaw_rate_deg`` (degrees/s)."""

    def notify_stop(self, i: int) -> None:
        """Notify-setpoint-stop: hand drone ``i`` back to the high-level commander."""

    def takeoff(self, i: int, height: float, duration: float) -> None:
        """High-level take-off of drone ``i`` to ``height`` (m) in ``duration`` (s)."""

    def land(self, i: int, duration: float) -> None:
        """High-level landing of drone ``i`` in ``duration`` (s)."""

    def stop(self, i: int) -> None:
        """Emergency stop of drone ``i``: motors off."""

    def log_packets(self, i: int) -> int:
        """Log packets received from drone ``i``."""

    def log_since(self, i: int, start: float) -> list[tuple[float, ...]]:
        """Drone ``i``'s logged (t, x, y, z, yaw_deg) from ``start`` (monotonic s) on."""


@dataclass(frozen=True)
class FlightConfig:
    """Settings of a flight.

    Attributes
    ----------
    height : flight height (m), at most ``MAX_HEIGHT``
    takeoff_duration, land_duration : of the high-level take-off and landing (s)
    land_settle : wait after the landing's duration before the links close (which stops
        the motors): the land command reaches a drone one radio latency after it is sent,
        and its trajectory ends that much later (s)
    min_battery : pre-flight: lowest ``pm.vbat`` accepted (V)
    land_battery : in flight: a drone's ``pm.vbat`` below this lands every drone (V)
    start_tolerance : pre-flight: most a position estimate may be off its start (m)
    max_state_age : a drone whose newest state is older is lost (s)
    setpoint_rate : velocity setpoints per second and drone (Hz), >= 10
    velocity_gain : K of the horizontal setpoint v_cmd + K (v_cmd - v_measured): it
        shortens the drones' velocity lag to about tau / (1 + K); 0 sends v_cmd alone
    height_gain : vertical velocity per metre of height error (1/s)
    max_climb : bound of that vertical velocity (m/s)
    keep_clear : after a drone is lost the others keep clear of it this long, then land (s)
    lag : the drones' velocity time constant, for the lost drone's drift (s)
    settle : wait after resetting the estimators before the pre-flight checks (s)
    state_timeout : pre-flight: wait at most this long for every drone's first state (s)
    """

    height: float = 0.5
    takeoff_duration: float = 1.5
    land_duration: float = 1.0
    land_settle: float = 0.3
    min_battery: float = 3.7
    land_battery: float = 3.3
    start_tolerance: float = 0.3
    max_state_age: float = 0.3
    setpoint_rate: float = 20.0
    velocity_gain: float = 1.5
    height_gain: float = 1.5
    max_climb: float = 0.3
    keep_clear: float = 2.5
    lag: float = 0.1
    settle: float = 0.5
    state_timeout: float = 2.0

    def __post_init__(self):
        for name in (
            "height",
            "takeoff_duration",
            "land_duration",
            "min_battery",
            "land_battery",
            "start_tolerance",
            "max_state_age",
            "setpoint_rate",
            "height_gain",
            "max_climb",
            "state_timeout",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(name, f"must be a positive number, got {value!r}")
        if self.height > MAX_HEIGHT:
            raise ConfigError(
                "height",
                f"must be <= {MAX_HEIGHT:g} m (an indoor arena's ceiling), got {self.height!r}",
            )
        for name in ("keep_clear", "lag", "settle", "land_settle", "velocity_gain"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(name, f"must be a number >= 0, got {value!r}")
        if self.setpoint_rate < 10:
            raise ConfigError(
                "setpoint_rate", f"must be >= 10 Hz (the 500 ms watchdog), got {self.setpoint_rate}"
            )


@dataclass
class DroneRecord:
    """What the flight recorded about one drone.

    Attributes
    ----------
    setpoint_times : monotonic times (s) of the velocity setpoints sent
    max_state_age : largest age of its newest state seen by the loop or the stream (s)
    lost_at : monotonic time (s) it was declared lost, or None
    lost_reason : why it was declared lost, or None
    last_setpoint_velocity : the last (vx, vy) sent (m/s)
    log_packets_at_start : log packets received before the control loop started
    """

    setpoint_times: list[float] = field(default_factory=list)
    max_state_age: float = 0.0
    lost_at: float | None = None
    lost_reason: str | None = None
    last_setpoint_velocity: tuple[float, float] = (0.0, 0.0)
    log_packets_at_start: int = 0


@dataclass
class FlightLog:
    """A flight at the control steps, plus what the safety logic did.

    Attributes
    ----------
    origin : monotonic time (s) of control step 0; every ``times`` is relative to it
    times : (T+1,) times of the recorded states (s)
    states : (T+1, M, 3) measured x, y, theta (m, m, rad), drone order = robot order
    heights : (T+1, M) measured z (m)
    commands : (T, M, nu) commands the agents gave
    active : (T+1, M) bool, False once a drone is lost
    results : (T, M) the controllers' StepResult, or None for a failed step
    outcome : "reached", "time", "interrupt", "estop", "link lost", "exception: ..."
    events : (monotonic s, text) of what the safety logic did
    """

    origin: float
    times: list[float] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    heights: list[np.ndarray] = field(default_factory=list)
    commands: list[np.ndarray] = field(default_factory=list)
    active: list[np.ndarray] = field(default_factory=list)
    results: list[list] = field(default_factory=list)
    outcome: str = ""
    events: list[tuple[float, str]] = field(default_factory=list)


class RecordingController:
    """A controller wrapper that keeps the last ``StepResult`` (None when ``step`` raised).

    Parameters
    ----------
    controller : the controller the agent steps
    """

    def __init__(self, controller):
        self.controller = controller
        self.last = None

    def __getattr__(self, name):
        return getattr(self.controller, name)

    def step(self, state, obstacles, messages, k):
        """The wrapped controller's step of ``state`` with ``obstacles`` and the neighbours'
        ``messages`` at step ``k``; the result is kept in ``last``."""
        self.last = None
        self.last = self.controller.step(state, obstacles, messages, k)
        return self.last


def _input_size(agent) -> int:
    """nu of an agent's controller (the length of its input bounds)."""
    return len(np.atleast_1d(getattr(agent.controller, "u_max", np.zeros(3))))


class Flight:
    """One flight of ``plant``'s drones, drone i flying agent i.

    Parameters
    ----------
    plant : the drones (``Plant``)
    agents : one ``runtime.Agent`` per drone, in the same order, each around a
        ``RecordingController``; their transports share ``network``
    network : the agents' ``runtime.transport.InProcessNetwork``; the flight sets its clock
    plant_transport : an endpoint of ``network`` the states are published on
    config : ``FlightConfig``
    reached : ``f(states (M, 3), active (M,)) -> bool``, the scenario's goal test
    duration : time limit of the mission after take-off (s)
    safety_radius : r_safety (m), for the lost drone's obstacle
    estop_on_interrupt : the first Ctrl-C stops the motors instead of landing
    """

    def __init__(
        self,
        plant: Plant,
        agents: Sequence,
        network,
        plant_transport,
        config: FlightConfig,
        reached: Callable[[np.ndarray, np.ndarray], bool],
        duration: float,
        safety_radius: float,
        estop_on_interrupt: bool = False,
    ):
        self.plant = plant
        self.agents = list(agents)
        self.network = network
        self.transport = plant_transport
        self.config = config
        self.reached = reached
        self.duration = float(duration)
        self.safety_radius = float(safety_radius)
        self.estop_on_interrupt = estop_on_interrupt
        M = len(plant)
        self.records = [DroneRecord() for _ in range(M)]
        self._lock = threading.Lock()
        self._setpoints = [(0.0, 0.0, 0.0)] * M  # world vx, vy (m/s), yaw rate (rad/s)
        self._streaming = np.zeros(M, dtype=bool)
        self._fresh = np.zeros(M, dtype=bool)  # a new command not sent yet
        self._lost = np.zeros(M, dtype=bool)
        self._lost_obstacles: dict[int, Obstacle] = {}
        self._request: str | None = None  # "land" or "estop"
        self._request_reason = ""
        self._wake = threading.Event()
        self._done = threading.Event()
        self.land_sent_at: float | None = None
        self.estop_sent_at: float | None = None
        self.signal_at: float | None = None
        self._signals: list[tuple[int, float]] = []  # (signum, monotonic s) not acted on yet
        self._signal_pipe: tuple[int | None, int | None] = (None, None)
        self.down_at: float | None = None
        self.events: list[tuple[float, str]] = []
        self._thread: threading.Thread | None = None
        self.origin = time.monotonic()
        for agent in self.agents:  # the lost drones become obstacles of every agent
            known = agent.obstacles
            agent.obstacles = lambda t, known=known: [*known(t), *self.lost_obstacles()]

    # -- requests (any thread, signal handlers) -------------------------------------------
    def request_land(self, reason: str) -> None:
        """Ask the commander thread to land every drone now, for ``reason`` (logged)."""
        with self._lock:
            if self._request is None:
                self._request, self._request_reason = "land", reason
        self._wake.set()

    def request_estop(self, reason: str) -> None:
        """Ask the commander thread to stop every drone's motors now, for ``reason``."""
        with self._lock:
            self._request, self._request_reason = "estop", reason
        self._wake.set()

    def interrupted(self, signum=None, frame=None, at: float | None = None) -> None:
        """Act on a signal ``signum`` (``frame`` as ``signal.signal`` passes it) received at
        ``at`` (monotonic s; default now): the first signal lands (or stops, with
        ``estop_on_interrupt``), the next one stops. Takes the flight's lock: call it from
        any thread but never as the main thread's signal handler (see ``signals``)."""
        now = time.monotonic() if at is None else at
        if self.signal_at is None:
            self.signal_at = now
        name = signal.Signals(signum).name if signum else "interrupt"
        if self._request is not None or self.estop_on_interrupt:
            self.request_estop(f"{name} (emergency stop)")
        else:
            self.request_land(name)

    def _record_signal(self, signum, frame) -> None:
        """The Python-level handler of SIGINT and SIGTERM while ``signals`` is active (it
        runs in the main thread): records the signal and wakes the watcher, taking no lock."""
        self._signals.append((signum, time.monotonic()))
        try:
            os.write(self._signal_pipe[1], b"s")
        except (OSError, TypeError):  # full or closed: the commander thread polls too
            pass

    def _take_signals(self) -> None:
        """Act on the recorded signals, oldest first (watcher or commander thread; each
        signal is taken once)."""
        while True:
            try:
                signum, at = self._signals.pop(0)
            except IndexError:
                return
            self.interrupted(signum, at=at)

    @contextmanager
    def signals(self):
        """Route SIGINT and SIGTERM to ``interrupted`` while the drones may fly (main
        thread only; elsewhere a no-op).

        ``interrupted`` takes the flight's lock, which the main thread holds for a moment
        every step, so it must not run in the Python signal handler (that runs in the main
        thread: a signal arriving inside the lock would wait for itself forever). The
        handler only records the signal and writes a byte to a pipe; a watcher thread
        reads it and calls ``interrupted``, and the commander thread also takes any
        recorded signal at each of its wake-ups (at least ``setpoint_rate`` times a second).
        """
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        wanted = (signal.SIGINT, signal.SIGTERM)
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        self._signal_pipe = (read_fd, write_fd)

        def watch():
            while os.read(read_fd, 64):  # end of file when ``signals`` ends
                self._take_signals()

        watcher = sigint.start_deaf(threading.Thread(target=watch, name="cf-signals", daemon=True))
        old = {s: signal.signal(s, self._record_signal) for s in wanted}
        try:
            yield
        finally:
            for s, handler in old.items():
                signal.signal(s, handler)
            self._signal_pipe = (None, None)
            os.close(write_fd)
            watcher.join(1.0)
            os.close(read_fd)
            self._take_signals()

    def _event(self, text: str) -> None:
        self.events.append((time.monotonic(), text))
        log.info("%s", text)

    # -- pre-flight ---------------------------------------------------------------------
    def preflight(self, starts: np.ndarray) -> None:
        """Battery and position checks of every drone against ``starts`` (M, 2) (m).

        Raises ``PreflightError`` naming every drone refused (one line).
        """
        cfg = self.config
        deadline = time.monotonic() + cfg.state_timeout
        while time.monotonic() < deadline and any(
            self.plant.state(i) is None for i in range(len(self.plant))
        ):
            if self._request is not None:
                raise PreflightError(f"pre-flight interrupted ({self._request_reason})")
            time.sleep(0.01)
        problems = []
        for i, name in enumerate(self.plant.names):
            s = self.plant.state(i)
            if s is None:
                problems.append(f"{name}: no state logged within {cfg.state_timeout:g} s")
                continue
            x, y, vbat = s[0], s[1], s[4]
            if vbat < cfg.min_battery:
                problems.append(f"{name}: battery {vbat:.2f} V below {cfg.min_battery:.2f} V")
            off = math.hypot(x - starts[i][0], y - starts[i][1])
            if off > cfg.start_tolerance:
                problems.append(
                    f"{name}: position estimate ({x:.2f}, {y:.2f}) is {off:.2f} m from its "
                    f"start ({starts[i][0]:.2f}, {starts[i][1]:.2f}), limit "
                    f"{cfg.start_tolerance:g} m"
                )
        if problems:
            raise PreflightError("pre-flight refused: " + "; ".join(problems))

    # -- the commander thread -----------------------------------------------------------
    def start_commander(self) -> None:
        """Start the thread that sends every in-flight packet."""
        thread = threading.Thread(target=self._commander, name="cf-commander", daemon=True)
        self._thread = sigint.start_deaf(thread)

    def stop_commander(self) -> None:
        """End the commander thread (after the landing)."""
        self._done.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def _commander(self) -> None:
        period = 1.0 / self.config.setpoint_rate
        next_send = time.monotonic()
        handled = None
        while not self._done.is_set():
            self._wake.wait(max(next_send - time.monotonic(), 0.0))
            self._wake.clear()
            self._take_signals()  # in case the watcher thread has not run yet
            with self._lock:
                request, reason = self._request, self._request_reason
            if request is not None and request != handled:
                handled = request
                self._handle_request(request, reason)
                continue
            now = time.monotonic()
            with self._lock:
                fresh = np.flatnonzero(self._fresh)
                self._fresh[:] = False
            if now >= next_send:
                next_send = max(next_send + period, now)
                if request is None:
                    self._stream(now)
                else:
                    self._check_ages(now)
            elif request is None and fresh.size:  # a new command goes out at once
                self._stream(now, only=fresh)

    def _handle_request(self, request: str, reason: str) -> None:
        M = len(self.plant)
        with self._lock:
            self._streaming[:] = False
        for i in range(M):
            try:
                if request == "estop":
                    self.plant.stop(i)
                else:
                    self.plant.notify_stop(i)
                    self.plant.land(i, self.config.land_duration)
            except Exception as err:  # one dead link must not keep the others flying
                log.warning("%s: %s failed: %s", self.plant.names[i], request, err)
        now = time.monotonic()
        if request == "estop":
            self.estop_sent_at = now
        else:
            self.land_sent_at = now
        self._event(f"{'emergency stop' if request == 'estop' else 'land'} sent to all: {reason}")

    def _check_ages(self, now: float) -> list[int]:
        """Update the ages; returns the drones that are newly lost."""
        newly = []
        for i in range(len(self.plant)):
            s = self.plant.state(i)
            age = math.inf if s is None else now - s[5]
            rec = self.records[i]
            why = self.plant.lost(i)
            if self._lost[i] or not self._streaming[i]:
                continue
            rec.max_state_age = max(rec.max_state_age, age)
            if age > self.config.max_state_age or why is not None:
                newly.append(i)
                self._declare_lost(i, now, why or f"state {age:.2f} s old")
        return newly

    def _declare_lost(self, i: int, now: float, why: str) -> None:
        with self._lock:
            if self._lost[i]:
                return
            self._lost[i] = True
            self._streaming[i] = False
        rec = self.records[i]
        rec.lost_at, rec.lost_reason = now, why
        self._lost_obstacles[i] = self._drift_obstacle(i, now)
        self._event(f"{self.plant.names[i]} lost: {why}; left to its firmware")
        try:  # if it still hears us, it lands; if not, its watchdog cuts the motors
            self.plant.notify_stop(i)
            self.plant.land(i, self.config.land_duration)
        except Exception as err:
            log.warning("%s: land after loss failed: %s", self.plant.names[i], err)

    def _drift_obstacle(self, i: int, now: float) -> Obstacle:
        """Where lost drone ``i`` can get to before its firmware levels it out, as a disc."""
        s = self.plant.state(i)
        rec = self.records[i]
        x, y = (s[0], s[1]) if s is not None else (0.0, 0.0)
        stamp = s[5] if s is not None else now
        vx, vy = rec.last_setpoint_velocity
        speed = math.hypot(vx, vy)
        last_sp = rec.setpoint_times[-1] if rec.setpoint_times else stamp
        reach = speed * (max(last_sp - stamp, 0.0) + FIRMWARE_LEVEL_AFTER + self.config.lag)
        if speed > 0:
            cx, cy = x + 0.5 * reach * vx / speed, y + 0.5 * reach * vy / speed
        else:
            cx, cy = x, y
        return Obstacle((cx, cy), self.safety_radius + 0.5 * reach + 0.02)

    def lost_obstacles(self) -> list[Obstacle]:
        """The lost drones as obstacles (their drift discs)."""
        return list(self._lost_obstacles.values())

    def set_command(self, i: int, state, command) -> None:
        """Stream ``command`` (the model's input, (v, phi, omega) or (u_x, u_y)) to drone
        ``i`` from now on, as the world velocity it means at ``state`` (x, y, theta): fixed
        over the step, as the model (eq. 4.5) holds the direction theta_k + phi. A lost
        drone is not streamed to again."""
        vx, vy, omega = command_to_world_velocity(state, command)
        with self._lock:
            if not self._lost[i]:
                self._setpoints[i] = (vx, vy, omega)
                self._streaming[i] = True
                self._fresh[i] = True
        self._wake.set()

    def send_setpoints(self, now: float) -> None:
        """One round of the stream at ``now`` (monotonic s): check the state ages, then send
        every streamed drone its velocity-world setpoint with the height hold."""
        self._stream(now)

    def _stream(self, now: float, only=None) -> None:
        self._check_ages(now)
        cfg = self.config
        for i in range(len(self.plant)) if only is None else only:
            with self._lock:
                if not self._streaming[i]:
                    continue
                vx, vy, omega = self._setpoints[i]
            s = self.plant.state(i)
            if s is None:
                continue
            z = s[2]
            vz = float(np.clip(cfg.height_gain * (cfg.height - z), -cfg.max_climb, cfg.max_climb))
            sent_x, sent_y = vx, vy
            if cfg.velocity_gain and len(s) >= 8:
                sent_x += cfg.velocity_gain * (vx - s[6])
                sent_y += cfg.velocity_gain * (vy - s[7])
            try:
                self.plant.send_velocity(i, sent_x, sent_y, vz, yaw_rate_to_firmware(omega))
            except Exception as err:
                log.warning("%s: setpoint failed: %s", self.plant.names[i], err)
                continue
            rec = self.records[i]
            rec.setpoint_times.append(time.monotonic())
            rec.last_setpoint_velocity = (vx, vy)

    # -- take-off, flight, landing --------------------------------------------------------
    def takeoff(self) -> None:
        """High-level take-off of every drone; waits until all are near the height."""
        cfg = self.config
        if self._request is not None:  # interrupted before the take-off: nothing takes off
            return
        for i in range(len(self.plant)):
            self.plant.takeoff(i, cfg.height, cfg.takeoff_duration)
        self._event(f"take-off to {cfg.height:g} m sent to all")
        deadline = time.monotonic() + cfg.takeoff_duration + 1.5
        while time.monotonic() < deadline:
            if self._request is not None:
                return
            heights = [self.plant.state(i) for i in range(len(self.plant))]
            if all(s is not None and s[2] >= 0.9 * cfg.height for s in heights):
                return
            time.sleep(0.02)
        low = [
            self.plant.names[i]
            for i in range(len(self.plant))
            if (s := self.plant.state(i)) is None or s[2] < 0.9 * cfg.height
        ]
        raise PreflightError(f"take-off failed: {', '.join(low)} below {0.9 * cfg.height:.2f} m")

    def fly(self, mission: Callable | None = None) -> FlightLog:
        """Take off, run the mission and land; every path out lands (or stops) the drones.

        Parameters
        ----------
        mission : ``f(flog)`` that flies the mission after the take-off; by default the
            agents of this flight stepped here (``bridge`` is the other one)

        The commander thread must not be running yet. Exceptions of the loop are re-raised
        once the drones are down.
        """
        M = len(self.plant)
        flog = FlightLog(origin=time.monotonic())
        self.start_commander()
        error = None
        try:
            self.takeoff()
            if self._request is None:
                (mission or self._loop)(flog)
        except BaseException as err:  # land first, then let it propagate
            error = err
            self.request_land(f"exception: {type(err).__name__}: {err}")
        finally:
            if self._request is None:
                self.request_land("end of flight")
            self._wait_down()
            self.stop_commander()
        flog.outcome = self._outcome(error)
        flog.events = list(self.events)
        for i in range(M):
            self.records[i].max_state_age = float(self.records[i].max_state_age)
        if error is not None:
            raise error
        return flog

    def _outcome(self, error) -> str:
        if self._request == "estop":
            return "estop"
        if error is not None:
            return f"exception: {type(error).__name__}"
        return self._request_reason or "landed"

    def _loop(self, flog: FlightLog) -> None:
        cfg = self.config
        M = len(self.plant)
        dt = self.agents[0].config.period
        origin = time.monotonic()
        flog.origin = origin
        self.origin = origin
        for i in range(M):
            self.records[i].log_packets_at_start = self.plant.log_packets(i)
        self.network.advance(0.0)
        keep_clear_until = None
        k = 0
        while True:
            tick = origin + k * dt
            wait = tick - time.monotonic()
            if wait > 0 and self._wake_wait(wait):
                return
            if self._request is not None:
                return
            now = time.monotonic()
            rel = now - origin
            self.network.advance(max(rel, self.network.time))
            self._check_ages(now)
            lost_at = [r.lost_at for r in self.records if r.lost_at is not None]
            if lost_at and keep_clear_until is None:
                keep_clear_until = min(lost_at) + cfg.keep_clear
            states, heights = np.zeros((M, 3)), np.zeros(M)
            for i in range(M):
                s = self.plant.state(i)
                if s is not None:
                    states[i] = self._measured(i, now)
                    heights[i] = s[2]
            active = ~self._lost.copy()
            flog.times.append(rel)
            flog.states.append(states)
            flog.heights.append(heights)
            flog.active.append(active)
            if keep_clear_until is not None and now >= keep_clear_until:
                self.request_land("link lost: the others kept clear, landing")
                return
            if self.reached(states, active):
                self.request_land("goal reached")
                return
            low = self._low_battery(active)
            if low:
                self.request_land(low)
                return
            if not active.any():
                self.request_land("every drone lost")
                return
            if rel >= self.duration:
                self.request_land("time limit")
                return
            commands, results = [], []
            for i, agent in enumerate(self.agents):
                if not active[i]:
                    commands.append(np.zeros(_input_size(agent)))
                    results.append(None)
                    continue
                s = self.plant.state(i)
                stamp = (s[5] - origin) if s is not None else rel
                key = topic(agent.swarm, "state", agent.robot)
                self.transport.publish(key, StateMessage(agent.robot, stamp, states[i]).to_bytes())
                command = agent.step_once(rel)
                if command is None:
                    command = np.zeros(_input_size(agent))
                commands.append(command)
                results.append(agent.controller.last)
                self.set_command(i, states[i], command)  # sent at once by the commander
            flog.commands.append(np.array(commands))
            flog.results.append(results)
            k += 1
            late = time.monotonic() - (origin + k * dt)
            if late > 0:  # a step overran the period: skip the ticks it ate
                k += math.ceil(late / dt)

    def bridge(
        self,
        flog: FlightLog,
        transport,
        swarm: str,
        period: float,
        rate: float = 50.0,
        start_timeout: float = 60.0,
        command_timeout: float = 0.5,
    ) -> None:
        """The mission with the agents elsewhere (``sqp-formation agent``, over Zenoh): this
        process is their plant, as ``sqp-formation world`` is in simulation.

        It publishes ``sqp/<swarm>/ctl/start`` (``t0`` on the transport's clock, 0.3 s
        ahead, repeated every 0.2 s), then at ``rate`` publishes each drone's logged state on
        ``sqp/<swarm>/state/<i>`` and streams the newest command of ``sqp/<swarm>/cmd/<i>``;
        a command older than ``command_timeout`` (s) is replaced by a stop (zero velocity).
        The drones land at the goal, at the time limit, on a signal, or as soon as one is
        lost (the remote agents cannot be told where it drifts). ``sqp/<swarm>/ctl/stop``
        is published however it ends. Records the states every ``period`` (s) in ``flog``.
        Call ``wait_for_agents`` before the take-off.

        Parameters
        ----------
        flog : the flight log to fill
        transport : an open ``runtime.zenoh_transport.ZenohTransport``
        swarm : the swarm name of the key expressions
        period : the agents' control period (s)
        rate : how often states are published (Hz)
        start_timeout : unused (``wait_for_agents`` waits); kept for the call's symmetry
        command_timeout : a command older than this is not flown (s)
        """
        M = len(self.plant)
        stop_key, start_key = f"sqp/{swarm}/ctl/stop", f"sqp/{swarm}/ctl/start"
        cmd_keys = [topic(swarm, "cmd", i) for i in range(M)]
        for key in cmd_keys:
            transport.subscribe(key)
        inputs = np.zeros((M, 3))  # the newest command flown, per drone (model inputs)
        try:
            t0 = transport.now() + 0.3
            start = json.dumps({"t0": t0, "robots": M}).encode()
            transport.publish(start_key, start)
            self._event(f"agents connected, start at t0 = {t0:.3f} on the transport's clock")
            origin = time.monotonic() + (t0 - transport.now())
            flog.origin = self.origin = origin
            last_start = next_record = 0.0
            last_stamp = [None] * M
            k = 0
            while self._request is None:
                now = time.monotonic()
                rel = now - origin
                if rel < 0:
                    time.sleep(min(-rel, 0.01))
                    continue
                clock = transport.now()
                self._check_ages(now)
                states = np.zeros((M, 3))
                for i in range(M):
                    s = self.plant.state(i)
                    if s is None or self._lost[i]:
                        continue
                    states[i] = self._measured(i, now)
                    msg = StateMessage(i, clock - (now - s[5]), states[i])
                    transport.publish(topic(swarm, "state", i), msg.to_bytes())
                for i in range(M):
                    got = transport.latest(cmd_keys[i])
                    command = None
                    if got is not None:
                        msg = CommandMessage.from_bytes(got[0])
                        if clock - msg.stamp <= command_timeout:
                            command = msg.command
                            if msg.stamp != last_stamp[i] or not self._streaming[i]:
                                last_stamp[i] = msg.stamp
                                self.set_command(i, states[i], command)
                                inputs[i, : command.size] = command
                    if command is None and self._streaming[i]:
                        self.set_command(i, states[i], np.zeros(3))
                        inputs[i] = 0.0
                active = ~self._lost.copy()
                if rel >= next_record:
                    flog.times.append(rel)
                    flog.states.append(states)
                    flog.heights.append(np.zeros(M))
                    flog.active.append(active)
                    if k > 0:
                        flog.commands.append(inputs.copy())
                        flog.results.append([None] * M)
                    k += 1
                    next_record += period
                if not active.all():
                    self.request_land("link lost: landing (the agents are remote)")
                elif self.reached(states, active):
                    self.request_land("goal reached")
                elif low := self._low_battery(active):
                    self.request_land(low)
                elif rel >= self.duration:
                    self.request_land("time limit")
                elif clock - last_start >= 0.2:
                    transport.publish(start_key, start)
                    last_start = clock
                self._wake_wait(1.0 / rate)
        finally:
            transport.publish(stop_key, b"plant done")

    def wait_for_agents(self, transport, swarm: str, timeout: float = 60.0) -> None:
        """Before the take-off of a ``bridge`` flight: declare ``sqp/<swarm>/alive/world`` and
        wait for every agent's liveliness token.

        Parameters
        ----------
        transport : an open ``runtime.zenoh_transport.ZenohTransport``
        swarm : the swarm name of the key expressions
        timeout : how long to wait (s); then ``PreflightError`` names the missing agents
        """
        M = len(self.plant)
        transport.declare_alive(f"sqp/{swarm}/alive/world")
        wanted = {f"sqp/{swarm}/alive/agent/{i}" for i in range(M)}
        asked = threading.Event()  # set once land or stop is requested: stop waiting

        def watch():
            while self._request is None and not asked.is_set():
                time.sleep(0.02)
            asked.set()

        sigint.start_deaf(threading.Thread(target=watch, name="cf-bridge-watch", daemon=True))
        try:
            if not transport.wait_alive(wanted, timeout=timeout, stop=asked):
                missing = sorted(k.rsplit("/", 1)[-1] for k in wanted - transport.alive())
                why = "interrupted" if self._request is not None else f"after {timeout:g} s"
                raise PreflightError(f"agents {', '.join(missing)} not connected ({why})")
        finally:
            asked.set()

    def _low_battery(self, active: np.ndarray) -> str | None:
        """Why to land for a flat battery (drone and voltage), or None."""
        for i in np.flatnonzero(active):
            s = self.plant.state(i)
            if s is not None and s[4] < self.config.land_battery:
                name = self.plant.names[i]
                return f"{name} battery {s[4]:.2f} V below {self.config.land_battery:.2f} V"
        return None

    def _measured(self, i: int, at: float) -> np.ndarray | None:
        """Drone ``i``'s newest logged state moved on to ``at`` (monotonic s) by its logged
        velocity (at most ``max_state_age`` ahead): (x, y, theta), or None."""
        s = self.plant.state(i)
        if s is None:
            return None
        vx, vy = (s[6], s[7]) if len(s) >= 8 else (0.0, 0.0)
        ahead = min(max(at - s[5], 0.0), self.config.max_state_age)
        return np.array([s[0] + ahead * vx, s[1] + ahead * vy, yaw_to_theta(s[3])])

    def _wake_wait(self, seconds: float) -> bool:
        """Sleep ``seconds`` unless land or stop is requested (then True)."""
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return False
            if self._request is not None:
                return True
            time.sleep(min(left, 0.01))

    def _wait_down(self) -> None:
        """Wait until every drone that can still hear us has landed: its landing time and
        ``land_settle`` are over and it is on the floor (or a margin of 1 s more has
        passed). A second signal meanwhile stops them. Sets ``down_at``."""
        sent = self.land_sent_at or time.monotonic()
        over = sent + self.config.land_duration + self.config.land_settle
        deadline = over + 1.0
        while time.monotonic() < deadline:
            if self.estop_sent_at is not None:
                break
            now = time.monotonic()
            down = self.land_sent_at is not None and now >= over
            for i in range(len(self.plant)):
                s = self.plant.state(i)
                if self._lost[i] or s is None or now - s[5] > self.config.max_state_age:
                    continue
                down = down and s[2] <= 0.03
            if down:
                break
            time.sleep(0.02)
        self.down_at = time.monotonic()

    # -- statistics -----------------------------------------------------------------------
    def drone_stats(self, end: float) -> list[dict]:
        """Per drone: setpoint rate and largest gap, state age, link quality (log packets
        received over those expected at the log rate) and loss, from ``origin`` to ``end``
        (monotonic s)."""
        out = []
        for i, name in enumerate(self.plant.names):
            rec = self.records[i]
            t = np.asarray(rec.setpoint_times)
            t = t[t >= self.origin]
            stop = rec.lost_at if rec.lost_at is not None else end
            span = max(stop - self.origin, 1e-9)
            rate = gap = None
            if t.size >= 2:
                rate = float((t.size - 1) / (t[-1] - t[0]))
                gap = float(np.diff(t).max())
            got = sum(1 for row in self.plant.log_since(i, self.origin) if row[0] <= stop)
            expected = span / (getattr(self.plant, "log_period_ms", 20) / 1000.0)
            out.append(
                {
                    "name": name,
                    "setpoints": int(t.size),
                    "setpoint_rate_hz": rate,
                    "setpoint_max_gap_s": gap,
                    "max_state_age_s": float(rec.max_state_age),
                    "link_quality": float(min(got / expected, 1.0)) if expected > 0 else None,
                    "lost_at_s": None if rec.lost_at is None else float(rec.lost_at - self.origin),
                    "lost_reason": rec.lost_reason,
                }
            )
        return out

"""A virtual Crazyflie swarm that speaks CRTP over UDP, one port per drone.

Real cflib connects to it with its own ``udp://`` link driver (one raw CRTP packet per
datagram: byte 0 the header ``(port << 4) | 0x0C | channel``, then 0-30 payload bytes,
little-endian fields). It answers every exchange cflib 0.1.34 makes to connect, log,
read and write parameters and fly: the link probe and protocol version (12), the log and
parameter TOCs (v2, with a CRC), log blocks (create, append, start, stop, delete, reset)
and their periodic data, parameter reads and writes, memories (none), the generic
commander (velocity-world, hover, stop, notify-setpoint-stop), the high-level commander
(take-off, land, go-to, stop), the legacy roll-pitch-yaw-thrust setpoint (thrust 0 turns
the motors off, as ``close_link()`` sends it), the supervisor (state bitfield, arm,
recover, emergency stop) and the echo that cflib's latency ping uses.

Physics (no attitude): the world velocity tracks the last velocity setpoint with a
first-order lag ``tau``; the yaw rate likewise; the high-level commander flies smooth
vertical take-off and landing trajectories and holds its position in between. The
firmware's setpoint watchdog: 500 ms without a low-level setpoint and the drone levels
out (its velocity setpoint becomes zero, so it decays with ``tau``); 2 s and the motors
are off: it falls to the floor and reports so (``supervisor.info``). The estimate is the
truth, except for an injected offset; writing ``kalman.resetEstimation = 1`` on the floor
puts the drone at ``kalman.initialX/Y/Z`` with yaw ``kalman.initialYaw`` (rad).

Faults: packet loss (setpoints in, log data out; never the request/answer exchanges,
which cflib's UDP link does not resend), the link dropped at a time after the first
velocity setpoint (the drone then hears and says nothing), and a sagging battery.

Every event is stamped with ``time.monotonic()``, the system-wide monotonic clock, so a
test can compare it with a signal sent from another process.
"""

from __future__ import annotations

import math
import selectors
import socket
import struct
import threading
import time
import zlib
from collections import deque
from dataclasses import dataclass, field

import numpy as np

# CRTP ports
PORT_CONSOLE, PORT_PARAM, PORT_COMMANDER, PORT_MEM, PORT_LOG = 0, 2, 3, 4, 5
PORT_GENERIC, PORT_HL, PORT_SUPERVISOR, PORT_PLATFORM, PORT_LINK = 7, 8, 9, 13, 15
PROTOCOL_VERSION = 12
ENOENT, EEXIST, ENOMEM, E2BIG = 2, 17, 12, 7

# log TOC: (group, name, type); 7 float, 2 uint16, 4 int8
LOG_TOC = (
    ("stateEstimate", "x", 7),
    ("stateEstimate", "y", 7),
    ("stateEstimate", "z", 7),
    ("stateEstimate", "vx", 7),
    ("stateEstimate", "vy", 7),
    ("stateEstimate", "vz", 7),
    ("stateEstimate", "roll", 7),
    ("stateEstimate", "pitch", 7),
    ("stateEstimate", "yaw", 7),
    ("stabilizer", "yaw", 7),
    ("pm", "vbat", 7),
    ("pm", "state", 4),
    ("supervisor", "info", 2),
)
# param TOC: (group, name, type byte); 0x08 uint8, 0x06 float, | 0x40 read-only
PARAM_TOC = (
    ("kalman", "resetEstimation", 0x08),
    ("kalman", "initialX", 0x06),
    ("kalman", "initialY", 0x06),
    ("kalman", "initialZ", 0x06),
    ("kalman", "initialYaw", 0x06),
    ("commander", "enHighLevel", 0x08),
    ("stabilizer", "estimator", 0x08),
    ("stabilizer", "controller", 0x08),
    ("firmware", "virtual", 0x08 | 0x40),
)
_LOG_FORMAT = {1: "<B", 2: "<H", 3: "<L", 4: "<b", 5: "<h", 6: "<i", 7: "<f", 8: "<e"}
_PARAM_FORMAT = {0x08: "<B", 0x06: "<f"}

# supervisor bits
BIT_CAN_BE_ARMED, BIT_IS_ARMED, BIT_CAN_FLY, BIT_IS_FLYING = 0, 1, 3, 4
BIT_IS_LOCKED, BIT_IS_CRASHED, BIT_HL_ACTIVE = 6, 7, 8


def header(port: int, channel: int) -> int:
    """The CRTP header byte of ``port`` and ``channel``."""
    return ((port & 0x0F) << 4) | 0x0C | (channel & 0x03)


def _toc_crc(toc) -> int:
    blob = b"".join(f"{g}.{n}:{t};".encode() for g, n, t in toc)
    return zlib.crc32(b"sqp-formation virtual crazyflie v1|" + blob)


@dataclass(frozen=True)
class VirtualPhysics:
    """Settings of the virtual drones' physics.

    Attributes
    ----------
    tau : time constant (s) of the first-order lag of the velocity and yaw rate
    level_after : watchdog: no low-level setpoint for this long (s) and the drone levels out
    motors_off_after : watchdog: ... and for this long (s) the motors are off
    rate : physics steps per second (Hz)
    """

    tau: float = 0.1
    level_after: float = 0.5
    motors_off_after: float = 2.0
    rate: float = 200.0


@dataclass(frozen=True)
class DroneFaults:
    """Faults injected into one virtual drone.

    Attributes
    ----------
    loss : probability (0..1) that a setpoint in or a log packet out is lost
    drop_link_at : the link goes silent this long (s) after the first velocity setpoint
    battery : battery voltage at start (V)
    sag : battery drop (V/s) while the motors run
    estimate_offset : (dx, dy) added to the reported position (m)
    hl_latency : high-level commands (take-off, land, stop) are handled this long after
        they arrive, the other packets at once (s): a command that reaches the drone late
        against the streamed ones, as on a loaded host
    seed : seed of the loss draws
    """

    loss: float = 0.0
    drop_link_at: float | None = None
    battery: float = 4.1
    sag: float = 0.0
    estimate_offset: tuple[float, float] = (0.0, 0.0)
    hl_latency: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class VirtualDroneSpec:
    """One virtual drone: its UDP port, where it sits (m) and its yaw (deg), its faults."""

    port: int
    position: tuple[float, float] = (0.0, 0.0)
    yaw_deg: float = 0.0
    faults: DroneFaults = field(default_factory=DroneFaults)


@dataclass
class _Block:
    entries: list[tuple[int, int]]  # (fetch type, log variable id)
    period_s: float = 0.1
    running: bool = False
    due: float = 0.0


class VirtualDrone:
    """One virtual Crazyflie: its CRTP state machine and physics. Not thread-safe on its
    own: ``VirtualSwarm`` calls it from its one server thread, under its lock."""

    def __init__(self, spec: VirtualDroneSpec, physics: VirtualPhysics, boot: float):
        self.spec = spec
        self.physics = physics
        self.boot = boot
        self.position = np.array([*spec.position, 0.0])
        self.velocity = np.zeros(3)
        self.yaw = math.radians(spec.yaw_deg)  # rad
        self.yaw_rate = 0.0  # rad/s
        self.mode = "landed"  # landed, hl, velocity, level, falling, locked
        self.setpoint = np.zeros(4)  # vx, vy, vz (m/s), yaw rate (rad/s)
        self.last_setpoint: float | None = None
        self.notify_until: float | None = None
        self.hl: dict | None = None
        self.motors_time = 0.0
        self.crashed = False
        self.armed = True
        self.link_dropped = False
        self.estopped = False
        self.first_velocity: float | None = None
        self.params = {
            "kalman.resetEstimation": 0,
            "kalman.initialX": 0.0,
            "kalman.initialY": 0.0,
            "kalman.initialZ": 0.0,
            "kalman.initialYaw": 0.0,
            "commander.enHighLevel": 1,
            "stabilizer.estimator": 2,
            "stabilizer.controller": 1,
            "firmware.virtual": 1,
        }
        self.blocks: dict[int, _Block] = {}
        self.events: list[tuple[float, str]] = []
        self.setpoint_times: list[float] = []
        self.last_raw_setpoint: tuple | None = None  # (type, four floats) as received
        self.packets_in = 0
        self.packets_out = 0
        self._rng = np.random.default_rng(spec.faults.seed)
        self.addr = None
        self.inbox: deque[tuple[float, bytes]] = deque()  # (due, packet) under hl_latency

    # ---- reporting ------------------------------------------------------------------
    def _event(self, now: float, kind: str) -> None:
        self.events.append((now, kind))

    def first_event(self, kind: str, after: float = -math.inf) -> float | None:
        """Monotonic time (s) of the first event ``kind`` at or after ``after``, or None."""
        return next((t for t, k in self.events if k == kind and t >= after), None)

    @property
    def flying(self) -> bool:
        return self.mode in ("hl", "velocity", "level") and self.position[2] > 0.0

    @property
    def battery(self) -> float:
        return self.spec.faults.battery - self.spec.faults.sag * self.motors_time

    def supervisor_bits(self) -> int:
        bits = (1 << BIT_CAN_BE_ARMED) | (1 << BIT_CAN_FLY) * (self.mode != "locked")
        bits |= (1 << BIT_IS_ARMED) * self.armed
        bits |= (1 << BIT_IS_FLYING) * self.flying
        bits |= (1 << BIT_IS_LOCKED) * (self.mode == "locked")
        bits |= (1 << BIT_IS_CRASHED) * self.crashed
        bits |= (1 << BIT_HL_ACTIVE) * (self.mode == "hl")
        return bits

    def log_value(self, name: str) -> float:
        dx, dy = self.spec.faults.estimate_offset
        values = {
            "stateEstimate.x": self.position[0] + dx,
            "stateEstimate.y": self.position[1] + dy,
            "stateEstimate.z": self.position[2],
            "stateEstimate.vx": self.velocity[0],
            "stateEstimate.vy": self.velocity[1],
            "stateEstimate.vz": self.velocity[2],
            "stateEstimate.roll": 0.0,
            "stateEstimate.pitch": 0.0,
            "stateEstimate.yaw": math.degrees(math.remainder(self.yaw, 2 * math.pi)),
            "stabilizer.yaw": math.degrees(math.remainder(self.yaw, 2 * math.pi)),
            "pm.vbat": self.battery,
            "pm.state": 0,
            "supervisor.info": self.supervisor_bits(),
        }
        return values[name]

    # ---- CRTP -----------------------------------------------------------------------
    def handle(self, data: bytes, now: float) -> list[bytes]:
        """Answer one datagram received at ``now``; returns the datagrams to send."""
        if self.link_dropped or not data:
            return []
        self.packets_in += 1
        if data[0] == 0xFF:  # null packet: cflib's scan probe
            return [b"\xff"]
        port, channel = (data[0] >> 4) & 0x0F, data[0] & 0x03
        payload = data[1:]
        handler = {
            PORT_LINK: self._link,
            PORT_PLATFORM: self._platform,
            PORT_LOG: self._log,
            PORT_PARAM: self._param,
            PORT_MEM: self._mem,
            PORT_GENERIC: self._generic,
            PORT_COMMANDER: self._rpyt,
            PORT_HL: self._high_level,
            PORT_SUPERVISOR: self._supervisor,
        }.get(port)
        if handler is None or (not payload and port not in (PORT_LINK,)):
            return []
        out = handler(channel, payload, now) or []
        return [bytes([header(p, c)]) + body for p, c, body in out]

    def _link(self, channel, payload, now):
        if channel == 0:  # echo (cflib's latency ping)
            return [(PORT_LINK, 0, payload)]
        if channel == 1:  # link service source: the magic string
            return [(PORT_LINK, 1, b"Bitcraze Crazyflie".ljust(30, b"\0"))]
        return []

    def _platform(self, channel, payload, now):
        if channel == 1 and payload[0] == 0:  # protocol version
            return [(PORT_PLATFORM, 1, bytes([0, PROTOCOL_VERSION]))]
        if channel == 1 and payload[0] == 1:  # firmware version
            return [(PORT_PLATFORM, 1, b"\x01virtual")]
        return []

    def _toc(self, port, toc, payload):
        cmd = payload[0]
        if cmd == 3:  # TOC info v2
            body = struct.pack("<BHIBB", 3, len(toc), _toc_crc(toc), 16, 128)
            return [(port, 0, body)]
        if cmd == 2 and len(payload) >= 3:  # TOC item v2
            idx = struct.unpack("<H", payload[1:3])[0]
            if idx >= len(toc):
                return []
            group, name, kind = toc[idx]
            body = struct.pack("<BHB", 2, idx, kind) + group.encode() + b"\0" + name.encode()
            return [(port, 0, body + b"\0")]
        return []

    def _log(self, channel, payload, now):
        if channel == 0:
            return self._toc(PORT_LOG, LOG_TOC, payload)
        if channel != 1:
            return []
        cmd = payload[0]
        if cmd == 5:  # reset
            self.blocks.clear()
            return [(PORT_LOG, 1, bytes([5, 0, 0]))]
        block = payload[1] if len(payload) > 1 else 0
        status = 0
        if cmd in (6, 7):  # create / append v2
            pairs = payload[2:]
            entries = [
                (pairs[i] & 0x0F, struct.unpack("<H", pairs[i + 1 : i + 3])[0])
                for i in range(0, len(pairs) - 2, 3)
            ]
            if any(vid >= len(LOG_TOC) for _, vid in entries):
                status = ENOENT
            elif cmd == 6 and block in self.blocks:
                status = EEXIST
            elif cmd == 7 and block not in self.blocks:
                status = ENOENT
            else:
                current = self.blocks.setdefault(block, _Block([])).entries
                size = sum(struct.calcsize(_LOG_FORMAT[t]) for t, _ in current + entries)
                if size > 26:
                    status = E2BIG
                else:
                    current.extend(entries)
        elif cmd == 3:  # start
            if block in self.blocks:
                b = self.blocks[block]
                b.period_s = max(payload[2], 1) * 0.01
                b.running, b.due = True, now
            else:
                status = ENOENT
        elif cmd == 4:  # stop
            if block in self.blocks:
                self.blocks[block].running = False
            else:
                status = ENOENT
        elif cmd == 2:  # delete
            status = 0 if self.blocks.pop(block, None) is not None else ENOENT
        else:
            return []
        return [(PORT_LOG, 1, bytes([cmd, block, status]))]

    def _param(self, channel, payload, now):
        if channel == 0:
            return self._toc(PORT_PARAM, PARAM_TOC, payload)
        if len(payload) < 2:
            return []
        if channel == 1:  # read v2
            pid = struct.unpack("<H", payload[:2])[0]
            if pid >= len(PARAM_TOC):
                return []
            return [(PORT_PARAM, 1, payload[:2] + b"\0" + self._param_bytes(pid))]
        if channel == 2:  # write v2: echo
            pid = struct.unpack("<H", payload[:2])[0]
            if pid >= len(PARAM_TOC) or PARAM_TOC[pid][2] & 0x40:
                return []
            group, name, kind = PARAM_TOC[pid]
            value = struct.unpack(_PARAM_FORMAT[kind & 0x0F], payload[2:])[0]
            self._set_param(f"{group}.{name}", value, now)
            return [(PORT_PARAM, 2, payload[:2] + self._param_bytes(pid))]
        return []

    def _param_bytes(self, pid: int) -> bytes:
        group, name, kind = PARAM_TOC[pid]
        return struct.pack(_PARAM_FORMAT[kind & 0x0F], self.params[f"{group}.{name}"])

    def _set_param(self, name: str, value, now: float) -> None:
        self.params[name] = value
        if name == "kalman.resetEstimation" and value and self.mode == "landed":
            p = self.params
            self.position = np.array(
                [p["kalman.initialX"], p["kalman.initialY"], max(p["kalman.initialZ"], 0.0)]
            )
            self.yaw = float(p["kalman.initialYaw"])
            self._event(now, "reset_estimation")

    def _mem(self, channel, payload, now):
        if channel == 0 and payload[0] == 1:  # number of memories
            return [(PORT_MEM, 0, bytes([1, 0]))]
        return []

    def _lose(self) -> bool:
        loss = self.spec.faults.loss
        return loss > 0.0 and self._rng.random() < loss

    def _generic(self, channel, payload, now):
        if channel == 1 and payload[0] == 0:  # notify setpoint stop
            remain = struct.unpack("<I", payload[1:5])[0] if len(payload) >= 5 else 0
            self.notify_until = now + remain / 1000.0
            self._event(now, "notify_stop")
            return []
        if channel != 0:
            return []
        kind = payload[0]
        if kind == 0:  # stop
            self._event(now, "stop")
            self._motors_off(now, "stop")
            return []
        if kind in (1, 8, 10) and len(payload) >= 17:
            if self._lose():
                return []
            a, b, c, d = struct.unpack("<ffff", payload[1:17])
            self.last_raw_setpoint = (kind, a, b, c, d)
            if kind == 10:  # hover: vx, vy, yaw rate (deg/s), z -> a height-holding vz
                sp = (a, b, 2.0 * (d - self.position[2]), c)
            else:
                sp = (a, b, c, -d if kind == 1 else d)  # legacy negates the yaw rate
            self.setpoint = np.array([sp[0], sp[1], sp[2], math.radians(sp[3])])
            self.last_setpoint = now
            self.notify_until = None
            self.setpoint_times.append(now)
            if self.first_velocity is None:
                self.first_velocity = now
                self._event(now, "first_velocity")
            if self.mode in ("landed", "hl", "level"):
                self.mode = "velocity"
        return []

    def _rpyt(self, channel, payload, now):
        if len(payload) >= 14:
            thrust = struct.unpack("<H", payload[12:14])[0]
            if thrust == 0:
                self._event(now, "zero_thrust")
                if self.mode != "landed":
                    self._motors_off(now, "zero_thrust")
        return []

    def _high_level(self, channel, payload, now):
        cmd = payload[0]
        if cmd in (7, 8) and len(payload) >= 15:  # take-off 2 / land 2
            _, height, yaw, use_current, duration = struct.unpack("<BffBf", payload[1:15])
            if self.mode in ("locked", "falling"):
                return []
            if self._low_level_priority():
                self._event(now, "hl_ignored")
                return []
            self._event(now, "takeoff" if cmd == 7 else "land")
            if cmd == 8 and self.mode == "landed":
                return []
            target_yaw = self.yaw if use_current else yaw
            self._start_hl(now, height, target_yaw, duration, land=cmd == 8)
        elif cmd == 3:  # stop: the motors off
            self._event(now, "hl_stop")
            self._motors_off(now, "hl_stop")
        elif cmd == 12 and len(payload) >= 24:  # go to 2
            _, relative, _, x, y, z, yaw, duration = struct.unpack("<BBBfffff", payload[1:24])
            if self.mode == "hl" and not self._low_level_priority():
                goal = np.array([x, y, z]) + (self.position if relative else 0.0)
                self.hl = {"t0": now, "p0": self.position.copy(), "p1": goal, "T": duration}
        return []

    def _supervisor(self, channel, payload, now):
        cmd = payload[0]
        if channel == 0 and cmd == 0x0C:
            return [(PORT_SUPERVISOR, 0, struct.pack("<BH", 0x8C, self.supervisor_bits()))]
        if channel == 1 and cmd == 1:  # arm
            self.armed = bool(payload[1]) if len(payload) > 1 else True
            return [(PORT_SUPERVISOR, 1, bytes([0x81, 1, int(self.armed)]))]
        if channel == 1 and cmd == 2:  # recover
            if self.mode == "locked":
                self.mode = "landed"
            self.crashed = False
            return [(PORT_SUPERVISOR, 1, bytes([0x82, 1, 1]))]
        if channel == 1 and cmd == 3:  # emergency stop
            self._event(now, "estop")
            self.estopped = True
            self._motors_off(now, "estop")
            if self.mode == "landed":
                self.mode = "locked"
        return []

    def _low_level_priority(self) -> bool:
        """Whether streamed setpoints still outrank the high-level commander: the firmware
        ignores it until notify-setpoint-stop (or until the watchdog cuts the motors)."""
        return self.mode in ("velocity", "level") and self.notify_until is None

    # ---- physics --------------------------------------------------------------------
    def _start_hl(self, now, height, yaw, duration, land: bool) -> None:
        if self.mode in ("landed",):
            self.velocity[:] = 0.0
        self.mode = "hl"
        p1 = self.position.copy()
        p1[2] = max(height, 0.0)
        self.hl = {
            "t0": now,
            "p0": self.position.copy(),
            "p1": p1,
            "T": max(duration, 0.05),
            "yaw": yaw,
            "land": land,
        }

    def _motors_off(self, now: float, reason: str) -> None:
        if self.mode in ("landed", "locked"):
            return
        self._event(now, f"motors_off:{reason}")
        self.mode = "falling" if self.position[2] > 0.0 else "landed"
        self.hl = None
        if self.mode == "landed":
            self.velocity[:] = 0.0

    def advance(self, now: float, dt: float) -> None:
        """Integrate the physics over ``dt`` (s) ending at ``now``."""
        ph = self.physics
        if self.mode in ("velocity", "level"):
            since = now - (self.last_setpoint if self.last_setpoint is not None else now)
            if self.notify_until is not None and now >= self.notify_until:
                self._start_hl(now, self.position[2], self.yaw, 0.05, land=False)
            elif since >= ph.motors_off_after:
                self._motors_off(now, "watchdog")
            elif since >= ph.level_after and self.mode == "velocity":
                self.mode = "level"
                self._event(now, "level")
        if self.mode != "landed" and self.mode != "locked":
            self.motors_time += dt * (self.mode != "falling")
        alpha = 1.0 - math.exp(-dt / ph.tau)
        if self.mode == "velocity":
            target = self.setpoint
        elif self.mode == "level":
            target = np.zeros(4)
        elif self.mode == "hl":
            target = self._hl_target(now)
        else:
            target = np.zeros(4)
        if self.mode == "falling":
            self.velocity[:2] += alpha * (0.0 - self.velocity[:2])
            self.velocity[2] -= 9.81 * dt
            self.yaw_rate = 0.0
        elif self.mode in ("landed", "locked"):
            self.velocity[:] = 0.0
            self.yaw_rate = 0.0
        else:
            self.velocity += alpha * (target[:3] - self.velocity)
            self.yaw_rate += alpha * (target[3] - self.yaw_rate)
        self.position += dt * self.velocity
        self.yaw += dt * self.yaw_rate
        if self.position[2] <= 0.0 and self.mode != "hl":
            self.position[2] = 0.0
            if self.mode == "falling":
                self.mode = "locked" if self.estopped else "landed"
                self.crashed = True
                self.velocity[:] = 0.0
                self._event(now, "hit_floor")
            elif self.mode in ("velocity", "level"):
                self.velocity[2] = max(self.velocity[2], 0.0)
        if self.mode == "hl" and self.hl is not None:
            done = now - self.hl["t0"] >= self.hl["T"]
            if done and self.hl.get("land") and self.hl["p1"][2] <= 0.05:
                self.position[2] = 0.0
                self.velocity[:] = 0.0
                self.mode = "landed"
                self.hl = None
                self._event(now, "landed")
        self.position[2] = max(self.position[2], 0.0)

    def _hl_target(self, now: float) -> np.ndarray:
        """Velocity setpoint (vx, vy, vz, yaw rate) that follows the high-level trajectory."""
        hl = self.hl
        if hl is None:
            return np.zeros(4)
        s = min(max((now - hl["t0"]) / hl["T"], 0.0), 1.0)
        smooth = s * s * (3.0 - 2.0 * s)
        want = hl["p0"] + smooth * (hl["p1"] - hl["p0"])
        feed = (6.0 * s * (1.0 - s) / hl["T"]) * (hl["p1"] - hl["p0"])
        v = feed + (want - self.position) / self.physics.tau
        yaw = hl.get("yaw", self.yaw)
        yaw_rate = math.remainder(yaw - self.yaw, 2 * math.pi) / max(hl["T"], 0.5)
        return np.array([*v, yaw_rate])

    def due_log_packets(self, now: float) -> list[bytes]:
        """Log data packets due at ``now``: ``[block, timestamp:u24 ms, values...]``."""
        out = []
        stamp = int((now - self.boot) * 1000.0) & 0xFFFFFF
        for bid, block in self.blocks.items():
            if not block.running or now < block.due:
                continue
            block.due = max(block.due + block.period_s, now - block.period_s)
            if self._lose():
                continue
            body = bytes([bid]) + stamp.to_bytes(3, "little")
            for kind, vid in block.entries:
                group, name, _ = LOG_TOC[vid]
                value = self.log_value(f"{group}.{name}")
                fmt = _LOG_FORMAT[kind]
                body += struct.pack(fmt, value if fmt in ("<f", "<e") else int(value))
            out.append(bytes([header(PORT_LOG, 2)]) + body)
        return out

    def next_due(self) -> float:
        return min((b.due for b in self.blocks.values() if b.running), default=math.inf)

    def check_link_drop(self, now: float) -> None:
        drop = self.spec.faults.drop_link_at
        if (
            drop is not None
            and not self.link_dropped
            and self.first_velocity is not None
            and now >= self.first_velocity + drop
        ):
            self.link_dropped = True
            self._event(now, "link_dropped")

    def setpoint_stats(self) -> dict:
        """Velocity setpoints received: count, rate (Hz) and the largest gap (s)."""
        t = np.asarray(self.setpoint_times)
        if t.size < 2:
            return {"count": int(t.size), "rate_hz": None, "max_gap_s": None}
        return {
            "count": int(t.size),
            "rate_hz": float((t.size - 1) / (t[-1] - t[0])),
            "max_gap_s": float(np.diff(t).max()),
        }


class VirtualSwarm:
    """Virtual Crazyflies, one UDP socket each on ``host``, served by one thread.

    Use as a context manager (or ``start()`` / ``close()``); ``close`` joins the thread
    and closes every socket.
    """

    def __init__(
        self,
        specs: list[VirtualDroneSpec],
        physics: VirtualPhysics | None = None,
        host: str = "127.0.0.1",
    ):
        self.physics = physics or VirtualPhysics()
        boot = time.monotonic()
        self.drones = [VirtualDrone(s, self.physics, boot) for s in specs]
        self.host = host
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._sockets: list[socket.socket] = []
        self._thread: threading.Thread | None = None
        self.track_period = 0.02  # s between recorded positions
        self.track_times: list[float] = []
        self.track_positions: list[np.ndarray] = []  # (M, 3) each, true positions (m)

    def start(self) -> VirtualSwarm:
        """Bind the sockets (an ``OSError`` names a port in use) and start serving."""
        self._selector = selectors.DefaultSelector()
        try:
            for i, drone in enumerate(self.drones):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._sockets.append(sock)
                sock.bind((self.host, drone.spec.port))
                sock.setblocking(False)
                self._selector.register(sock, selectors.EVENT_READ, i)
        except OSError:
            self.close()
            raise
        self._thread = threading.Thread(target=self._serve, name="virtual-crazyflie", daemon=True)
        self._thread.start()
        return self

    def __enter__(self) -> VirtualSwarm:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop serving and close every socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for sock in self._sockets:
            sock.close()
        self._sockets.clear()
        if getattr(self, "_selector", None) is not None:
            self._selector.close()
            self._selector = None

    def _serve(self) -> None:
        step = 1.0 / self.physics.rate
        last = time.monotonic()
        while not self._stop.is_set():
            with self.lock:
                wake = min([d.next_due() for d in self.drones] + [last + step])
                wake = min([wake] + [d.inbox[0][0] for d in self.drones if d.inbox])
            timeout = min(max(wake - time.monotonic(), 0.0), step)
            ready = self._selector.select(timeout)
            now = time.monotonic()
            with self.lock:
                for key, _ in ready:
                    self._receive(key.fileobj, self.drones[key.data], now)
                for i, d in enumerate(self.drones):
                    while d.inbox and d.inbox[0][0] <= now:
                        for packet in d.handle(d.inbox.popleft()[1], now):
                            self._send(self._sockets[i], d, packet)
                while now - last >= step:
                    last += step
                    for d in self.drones:
                        d.advance(last, step)
                if not self.track_times or now - self.track_times[-1] >= self.track_period:
                    self.track_times.append(now)
                    self.track_positions.append(np.array([d.position for d in self.drones]))
                for i, d in enumerate(self.drones):
                    d.check_link_drop(now)
                    if d.link_dropped or d.addr is None:
                        continue
                    for packet in d.due_log_packets(now):
                        self._send(self._sockets[i], d, packet)

    def _receive(self, sock: socket.socket, drone: VirtualDrone, now: float) -> None:
        for _ in range(64):
            try:
                data, addr = sock.recvfrom(64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if drone.link_dropped:
                continue
            drone.addr = addr
            late = drone.spec.faults.hl_latency
            if late > 0 and data and (data[0] >> 4) & 0x0F == PORT_HL:
                drone.inbox.append((now + late, data))
                continue
            for packet in drone.handle(data, now):
                self._send(sock, drone, packet)

    @staticmethod
    def _send(sock: socket.socket, drone: VirtualDrone, packet: bytes) -> None:
        try:
            sock.sendto(packet, drone.addr)
            drone.packets_out += 1
        except OSError:
            pass

    def tracks(self) -> tuple[np.ndarray, np.ndarray]:
        """Recorded true positions: times (T,) monotonic s and positions (T, M, 3) m."""
        with self.lock:
            times = np.array(self.track_times)
            pos = np.array(self.track_positions).reshape(len(times), len(self.drones), 3)
        return times, pos

    def min_distances(self, after: float | None = None) -> np.ndarray:
        """Smallest horizontal distance (m) between each pair of drones from ``after``
        (monotonic s; default the first take-off) on, (M, M) with inf on the diagonal; inf
        when nothing was recorded."""
        if after is None:
            with self.lock:
                takeoffs = [d.first_event("takeoff") for d in self.drones]
            after = min((t for t in takeoffs if t is not None), default=math.inf)
        times, pos = self.tracks()
        M = len(self.drones)
        pos = pos[times >= after]
        if not len(pos):
            return np.full((M, M), np.inf)
        d = np.linalg.norm(pos[:, :, None, :2] - pos[:, None, :, :2], axis=3).min(axis=0)
        d[np.arange(M), np.arange(M)] = np.inf
        return d

    def summary(self) -> list[dict]:
        """Per drone: port, mode, position (m), battery (V), setpoint statistics, the time
        from its last setpoint to its motors going off (s, or None) and its events."""
        with self.lock:
            out = []
            for d in self.drones:
                off = next((t for t, k in d.events if k.startswith("motors_off")), None)
                last = d.last_setpoint
                out.append(
                    {
                        "port": d.spec.port,
                        "mode": d.mode,
                        "position_m": [float(v) for v in d.position],
                        "battery_v": float(d.battery),
                        "crashed": d.crashed,
                        "link_dropped": d.link_dropped,
                        "setpoints": d.setpoint_stats(),
                        "motors_off_after_last_setpoint_s": None
                        if off is None or last is None or off < last
                        else float(off - last),
                        "events": [(float(t), k) for t, k in d.events],
                    }
                )
            return out

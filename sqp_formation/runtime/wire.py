"""What the runtime's processes send each other besides plans: states and commands.

Plans travel in the existing ``sqp_formation.messages.PlanMessage`` format, unchanged; its
``time`` field carries the sender's clock at the step (see ``docs/runtime.md``).

Wire format of ``StateMessage`` and ``CommandMessage`` (little-endian, no padding):

======  =========  =============  ==============================================
offset  field      type           meaning
======  =========  =============  ==============================================
0       magic      4 bytes        ``b"SQPS"`` (state) or ``b"SQPC"`` (command)
4       robot      u16            robot id
6       count      u16            vector length (nx for a state, nu for a command)
8       stamp      f64            sender's clock when the values held (s)
16      values     count x f64    the state (x, y, theta) or command (v, phi, omega)
======  =========  =============  ==============================================
"""

import struct
from dataclasses import dataclass

import numpy as np

_HEADER = struct.Struct("<4sHHd")
_KINDS = ("state", "cmd", "plan")


def topic(swarm: str, kind: str, robot: int) -> str:
    """Key expression ``sqp/<swarm>/<kind>/<robot>``.

    Parameters
    ----------
    swarm : swarm name, one key segment (no ``/ * $ # ?``)
    kind : ``"state"``, ``"cmd"`` or ``"plan"``
    robot : robot id
    """
    if kind not in _KINDS:
        raise ValueError(f"kind: must be one of {_KINDS}, got {kind!r}")
    return f"sqp/{check_swarm(swarm)}/{kind}/{int(robot)}"


def check_swarm(swarm: str) -> str:
    """``swarm`` if it is one key segment Zenoh takes literally, else ValueError."""
    if not swarm or any(c in swarm for c in "/*$#?"):
        raise ValueError(f"swarm: need a non-empty name without / * $ # ?, got {swarm!r}")
    return swarm


def _encode(magic: bytes, robot: int, stamp: float, values: np.ndarray) -> bytes:
    values = np.asarray(values, dtype="<f8").ravel()
    return _HEADER.pack(magic, int(robot), values.size, float(stamp)) + values.tobytes()


def _decode(magic: bytes, name: str, data) -> tuple[int, float, np.ndarray]:
    data = bytes(data)
    if len(data) < _HEADER.size:
        raise ValueError(f"{name}: truncated, need {_HEADER.size} header bytes, got {len(data)}")
    got, robot, count, stamp = _HEADER.unpack_from(data)
    if got != magic:
        raise ValueError(f"{name}: bad magic {got!r}, expected {magic!r}")
    if len(data) != _HEADER.size + 8 * count:
        raise ValueError(f"{name}: {count} values need {_HEADER.size + 8 * count} bytes")
    values = np.frombuffer(data, dtype="<f8", count=count, offset=_HEADER.size).astype(float)
    return robot, stamp, values


@dataclass(frozen=True, eq=False)
class StateMessage:
    """A robot's measured state, as the plant (world or Crazyflie bridge) publishes it.

    Attributes
    ----------
    robot : robot id
    stamp : the publisher's clock when the state was measured (s)
    state : (nx,) float64, (x, y, theta) in m, m, rad
    """

    robot: int
    stamp: float
    state: np.ndarray

    def to_bytes(self) -> bytes:
        """Encode (module docstring)."""
        return _encode(b"SQPS", self.robot, self.stamp, self.state)

    @classmethod
    def from_bytes(cls, data) -> "StateMessage":
        """Decode ``data`` (bytes); a malformed buffer raises a one-line ``ValueError``."""
        return cls(*_decode(b"SQPS", "StateMessage", data))


@dataclass(frozen=True, eq=False)
class CommandMessage:
    """A robot's command, as its agent publishes it.

    Attributes
    ----------
    robot : robot id
    stamp : the agent's clock when the command was computed (s)
    command : (nu,) float64 model inputs, (v, phi, omega) in m/s, rad, rad/s
    """

    robot: int
    stamp: float
    command: np.ndarray

    def to_bytes(self) -> bytes:
        """Encode (module docstring)."""
        return _encode(b"SQPC", self.robot, self.stamp, self.command)

    @classmethod
    def from_bytes(cls, data) -> "CommandMessage":
        """Decode ``data`` (bytes); a malformed buffer raises a one-line ``ValueError``."""
        return cls(*_decode(b"SQPC", "CommandMessage", data))

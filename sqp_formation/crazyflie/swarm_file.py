"""The swarm file: which Crazyflie flies which scenario robot, in crazyswarm2's style.

A YAML file with one entry per drone under ``robots`` (crazyswarm2's ``crazyflies.yaml``
layout; its ``robot_types`` and ``all`` sections are allowed and ignored)::

    robots:
      cf1:
        enabled: true                   # optional, default true; disabled drones are skipped
        uri: radio://0/80/2M/E7E7E7E701 # or udp://127.0.0.1:19850 for a virtual drone
        robot: 0                        # the scenario's robot index this drone flies
        initial_position: [3.5, 0.0, 0.0]  # optional (m): written to the Kalman filter
        initial_yaw_deg: 180.0          # optional (deg), with initial_position
        type: cf21                      # optional, ignored

Every value is checked on loading; an error names the file and the field, e.g.
``virtual4.yaml: robots.cf2.uri: missing``. PyYAML comes with cflib (the ``crazyflie``
extra), so reading a swarm file needs nothing more than flying one does.
"""

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from sqp_formation.errors import ConfigError
from sqp_formation.validation import read_text

_URI_SCHEMES = ("radio://", "udp://", "usb://", "tcp://")
_ENTRY_KEYS = {"enabled", "uri", "robot", "initial_position", "initial_yaw_deg", "type"}
_TOP_KEYS = {"robots", "robot_types", "all", "fileversion"}


@dataclass(frozen=True)
class CrazyflieEntry:
    """One drone of the swarm file.

    Attributes
    ----------
    name : its key in the file (``cf1``); used in every message about the drone
    uri : cflib link URI (``radio://...``, ``udp://host:port``, ...)
    robot : index of the scenario robot it flies
    initial_position : (x, y, z) written to ``kalman.initialX/Y/Z`` before the
        estimator is reset (m), or None to leave the estimator alone
    initial_yaw_deg : yaw written to ``kalman.initialYaw`` (converted to rad) with the
        initial position (deg)
    """

    name: str
    uri: str
    robot: int
    initial_position: tuple[float, float, float] | None = None
    initial_yaw_deg: float = 0.0


def load_swarm_file(path, robots: int | None = None) -> tuple[CrazyflieEntry, ...]:
    """Read and check a swarm file.

    Parameters
    ----------
    path : the YAML file
    robots : the scenario's robot count; every entry's ``robot`` must be below it (None:
        not checked)

    Returns
    -------
    The enabled entries, in file order.

    Raises
    ------
    ConfigError
        A missing file, bad YAML or a bad value (the message names the file and field).
    """
    path = Path(path)
    try:
        import yaml
    except ImportError:  # pragma: no cover - cflib pulls PyYAML in
        raise ConfigError(
            "crazyflies", "reading a swarm file needs PyYAML: pip install sqp-formation[crazyflie]"
        ) from None
    text = read_text("crazyflies", path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        line = str(err).replace("\n", " ")
        raise ConfigError(path.name, f"not valid YAML: {line}") from None
    try:
        return parse_swarm(data, robots)
    except ConfigError as err:
        raise ConfigError(f"{path.name}: {err.field}", err.problem) from None


def parse_swarm(data, robots: int | None = None) -> tuple[CrazyflieEntry, ...]:
    """Check the parsed content of a swarm file (see ``load_swarm_file``).

    Parameters
    ----------
    data : the mapping read from the file
    robots : the scenario's robot count, or None

    Returns
    -------
    The enabled entries, in file order.
    """
    if not isinstance(data, dict) or "robots" not in data:
        raise ConfigError("robots", "missing: the file needs a 'robots' mapping")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ConfigError(sorted(unknown)[0], f"unknown section (allowed: {sorted(_TOP_KEYS)})")
    table = data["robots"]
    if not isinstance(table, dict) or not table:
        raise ConfigError("robots", "must map drone names to their settings")
    entries: list[CrazyflieEntry] = []
    seen_uri: dict[str, str] = {}
    seen_robot: dict[int, str] = {}
    for name, spec in table.items():
        where = f"robots.{name}"
        if not isinstance(spec, dict):
            raise ConfigError(where, "must be a mapping with uri and robot")
        unknown = set(spec) - _ENTRY_KEYS
        if unknown:
            raise ConfigError(f"{where}.{sorted(unknown)[0]}", "unknown key")
        enabled = spec.get("enabled", True)
        if not isinstance(enabled, bool):
            raise ConfigError(f"{where}.enabled", f"must be true or false, got {enabled!r}")
        if not enabled:
            continue
        entry = _entry(str(name), spec, where, robots)
        if entry.uri in seen_uri:
            raise ConfigError(f"{where}.uri", f"{entry.uri} is also {seen_uri[entry.uri]}'s")
        if entry.robot in seen_robot:
            raise ConfigError(
                f"{where}.robot",
                f"robot {entry.robot} is already flown by {seen_robot[entry.robot]}",
            )
        seen_uri[entry.uri] = entry.name
        seen_robot[entry.robot] = entry.name
        entries.append(entry)
    if not entries:
        raise ConfigError("robots", "no enabled drone")
    return tuple(entries)


def check_covers(entries: Sequence[CrazyflieEntry], robots: int) -> None:
    """Every scenario robot 0..robots-1 has a drone.

    Parameters
    ----------
    entries : the swarm file's entries
    robots : the scenario's robot count
    """
    missing = sorted(set(range(robots)) - {e.robot for e in entries})
    if missing:
        raise ConfigError("robots", f"no drone flies scenario robot(s) {missing}")


def _entry(name: str, spec: dict, where: str, robots: int | None) -> CrazyflieEntry:
    uri = spec.get("uri")
    if uri is None:
        raise ConfigError(f"{where}.uri", "missing")
    if not isinstance(uri, str) or not uri.startswith(_URI_SCHEMES):
        raise ConfigError(f"{where}.uri", f"expected one of {_URI_SCHEMES}..., got {uri!r}")
    robot = spec.get("robot")
    if robot is None:
        raise ConfigError(f"{where}.robot", "missing (the scenario robot index it flies)")
    if isinstance(robot, bool) or not isinstance(robot, int) or robot < 0:
        raise ConfigError(f"{where}.robot", f"must be an integer >= 0, got {robot!r}")
    if robots is not None and robot >= robots:
        raise ConfigError(
            f"{where}.robot", f"index {robot} is not in the scenario (robots 0..{robots - 1})"
        )
    initial = spec.get("initial_position")
    if initial is not None:
        if (
            not isinstance(initial, list | tuple)
            or len(initial) not in (2, 3)
            or not all(_finite(v) for v in initial)
        ):
            raise ConfigError(
                f"{where}.initial_position", f"expected [x, y] or [x, y, z] in m, got {initial!r}"
            )
        initial = tuple(float(v) for v in initial) + (0.0,) * (3 - len(initial))
    yaw = spec.get("initial_yaw_deg", 0.0)
    if not _finite(yaw):
        raise ConfigError(f"{where}.initial_yaw_deg", f"must be a number, got {yaw!r}")
    if "initial_yaw_deg" in spec and initial is None:
        raise ConfigError(f"{where}.initial_yaw_deg", "needs initial_position")
    return CrazyflieEntry(name, uri, robot, initial, float(yaw))


def _finite(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)

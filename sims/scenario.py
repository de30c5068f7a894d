"""Scenario files (TOML): robots, obstacles, map and controller settings.

A scenario file looks like this (every section but ``[[robots]]`` is optional)::

    name = "obstacle"
    description = "one robot past one static obstacle"
    duration = 40.0            # time limit (s)
    goal_tolerance = 0.1       # reached when every robot is this close to its goal (m)

    [[robots]]
    start = [0.0, 0.0, 0.0]    # x (m), y (m), heading (rad)
    goal = [4.0, 0.0, 0.0]

    [[obstacles]]
    position = [2.0, 0.05]     # centre at t = 0 (m)
    radius = 0.5               # (m)
    velocity = [0.0, 0.0]      # constant velocity (m/s)

    [map]
    x = [-2.0, 7.0]            # map bounds (m), eq. 4.8c
    y = [-3.0, 3.0]

    [controller]               # any field of ControllerConfig / MPCConfig
    horizon = 20
    [controller.robot]         # RobotGeometry: radius, safety_distance
    [controller.relaxation.obstacle]   # mode = "hard" | "soft", l1_weight, l2_weight
    [controller.solver]        # SolverConfig
    [controller.sqp]           # SQPConfig

Every value is checked on loading; an error names the field by its dotted path.
"""

import math
import tomllib
from collections.abc import Sequence
from dataclasses import MISSING, dataclass, fields, is_dataclass, replace
from pathlib import Path

import numpy as np

from sims.formation_spec import FormationEvent, FormationSpec, parse_events, parse_formation
from sqp_formation.config import (
    AvoidanceConfig,
    ControllerConfig,
    FormationConfig,
    MPCConfig,
    Relaxation,
    RelaxationConfig,
    RobotGeometry,
    SolverConfig,
    SQPConfig,
)
from sqp_formation.errors import ConfigError
from sqp_formation.obstacles import Obstacle
from sqp_formation.validation import positive, read_text, vector

SCENARIO_DIR = Path(__file__).parent / "scenarios"
_CONTROLLER_SECTIONS = {
    "avoidance": AvoidanceConfig,
    "formation": FormationConfig,
    "robot": RobotGeometry,
    "solver": SolverConfig,
    "sqp": SQPConfig,
}
_TOP_KEYS = {
    "formation",
    "events",
    "name",
    "description",
    "duration",
    "goal_tolerance",
    "robots",
    "obstacles",
    "map",
    "controller",
}


@dataclass(frozen=True)
class RobotSpec:
    """Start and goal state of one robot, each (x, y, theta) in m, m, rad ((x, y) for the
    single integrator)."""

    start: tuple[float, ...]
    goal: tuple[float, ...]


@dataclass(frozen=True)
class Scenario:
    """A closed-loop experiment."""

    name: str
    description: str
    robots: tuple[RobotSpec, ...]
    obstacles: tuple[Obstacle, ...]
    controller: ControllerConfig
    duration: float = 40.0
    goal_tolerance: float = 0.1
    formation: FormationSpec | None = None
    events: tuple[FormationEvent, ...] = ()

    def with_horizon(self, horizon: int) -> "Scenario":
        """The same scenario with another prediction horizon N."""
        return self.with_overrides(horizon=horizon)

    def with_solver(self, backend: str, **settings) -> "Scenario":
        """The same scenario with another QP back-end (and solver settings)."""
        c = self.controller
        solver = replace(c.solver, backend=backend, **settings)
        return replace(self, controller=replace(c, solver=solver))

    def with_settings(self, assignments: Sequence[str]) -> "Scenario":
        """The same scenario with controller settings as ``KEY=VALUE`` (the CLI's ``--set``).

        KEY is a field as the ``[controller]`` table of a scenario file spells it:
        ``solver.eps_rel``, ``formation.damping``, ``relaxation.robot.l1_weight``, or an
        MPC field at the top (``horizon``, ``v_max``). VALUE is read as a TOML value, or as a
        string when it is not one (``solver.origin=robot``). Errors name ``--set KEY``.

        ``model="single_integrator"`` on a scenario of (x, y, theta) starts and goals (every
        built-in one) drops the headings: the single integrator's state is (x, y), and a
        heading means nothing to it (``_states_for_model``). Obstacles, the map, a formation
        and its events are positions and apply unchanged. The other way, ``model="polar"``
        on (x, y) states, is refused: a heading would have to be invented.
        """
        c = self.controller
        for text in assignments:
            key, sep, raw = text.partition("=")
            key = key.strip()
            if not sep or not key:
                raise ConfigError("--set", f"expected KEY=VALUE, got {text!r}")
            try:
                value = tomllib.loads(f"v = {raw}")["v"]
            except tomllib.TOMLDecodeError:
                value = raw.strip()
            try:
                c = _assign(c, key.split("."), value)
            except ConfigError as err:
                raise ConfigError(f"--set {key}", err.problem) from None
        robots = _states_for_model(self.robots, c.mpc.model)
        return replace(self, controller=c, robots=robots)

    def with_overrides(self, horizon=None, **avoidance) -> "Scenario":
        """The same scenario with another horizon and/or ``AvoidanceConfig`` fields.

        ``None`` values are left as they are; errors name the field as
        ``controller.<field>`` or ``controller.avoidance.<field>``.
        """
        c = self.controller
        try:
            if horizon is not None:
                c = replace(c, mpc=replace(c.mpc, horizon=horizon))
        except ConfigError as err:
            raise ConfigError(f"controller.{err.field}", err.problem) from None
        changes = {k: v for k, v in avoidance.items() if v is not None}
        try:
            if changes:
                c = replace(c, avoidance=replace(c.avoidance, **changes))
        except ConfigError as err:
            raise ConfigError(f"controller.avoidance.{err.field}", err.problem) from None
        return replace(self, controller=c)


def _states_for_model(robots: tuple[RobotSpec, ...], model: str) -> tuple[RobotSpec, ...]:
    """``robots`` with starts and goals of the dimension ``model`` steps: (x, y, theta) for
    ``"polar"``, (x, y) for ``"single_integrator"``.

    Parameters
    ----------
    robots : the scenario's robots, each start and goal (x, y) or (x, y, theta)
    model : ``MPCConfig.model``

    Returns
    -------
    The same tuple when the dimension fits; (x, y, theta) states cut to (x, y) for the
    single integrator (the heading is no part of its state).

    Raises
    ------
    ConfigError
        naming ``--set model`` for the polar model on (x, y) states (no heading to start or
        end with).
    """
    nx = 3 if model == "polar" else 2
    if all(len(r.start) == nx and len(r.goal) == nx for r in robots):
        return robots
    if nx == 2:
        return tuple(RobotSpec(r.start[:2], r.goal[:2]) for r in robots)
    raise ConfigError(
        "--set model",
        f"{model!r} needs (x, y, theta) starts and goals, the scenario's are (x, y): "
        "give each robot a heading in the scenario file",
    )


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with the package (files and generated ones)."""
    return sorted([p.stem for p in SCENARIO_DIR.glob("*.toml")] + [*GENERATED, "random"])


MAX_ROBOTS = 65536
"""Most robots a generated scenario has: a message's sender id is a u16."""
MAX_OBSTACLES = 1000
"""Most obstacles a ``random`` scenario places (each is a QP slot's candidate)."""
MAX_DENSITY = 1e6
"""Largest ``random`` density (m^2 per robot): a kilometre square each."""
MAX_SEEDS = 10_000
"""Most seeds of one scenario a command runs (``run --seeds``, a sweep grid's cell): the
runs or trials are listed, and run's closed loops kept, in memory."""


def circle_scenario(robots: int = 8, seed: int = 0) -> Scenario:
    """M robots on a circle of radius max(3.5, 0.45 M) swap to the antipode.

    Starts are perturbed by 0.03 m in a seeded random direction to break the symmetry;
    every robot faces its goal.
    """
    from sqp_formation.validation import integer

    M = integer("robots", robots, minimum=1, maximum=MAX_ROBOTS)
    radius = max(3.5, 0.45 * M)
    angles = 2 * math.pi * np.arange(M) / M
    rng = np.random.default_rng(seed)
    jitter = rng.uniform(0, 2 * math.pi, M)
    specs = []
    for a, j in zip(angles, jitter, strict=True):
        heading = float(np.arctan2(-math.sin(a), -math.cos(a)))
        start = (
            radius * math.cos(a) + 0.03 * math.cos(j),
            radius * math.sin(a) + 0.03 * math.sin(j),
        )
        goal = (-radius * math.cos(a), -radius * math.sin(a))
        specs.append(RobotSpec((*start, heading), (*goal, heading)))
    controller = fitted_slots(ControllerConfig(), M, 0)
    _check_geometry(specs, [], controller)
    return Scenario(
        name="circle",
        description=f"{M} robots swap to the antipode on a circle of radius {radius:.2f} m",
        robots=tuple(specs),
        obstacles=(),
        controller=controller,
        duration=2 * radius / 0.4 + 20.0,
    )


def fitted_slots(
    controller: ControllerConfig, robots: int, obstacles: int, table: dict | None = None
) -> ControllerConfig:
    """``controller`` with no QP slot that a scenario of ``robots`` robots and
    ``obstacles`` obstacles (static and moving) leaves empty for certain: ``max_obstacles``
    at most ``obstacles``, and no neighbour slot for a lone robot.

    A slot nothing can fill is a block of rows with infinite bounds and their slack
    variables (one per row and step): it never binds, so the QP's solution is the same
    without it, but OSQP still scales, factorises and iterates over it (swap4 at N = 20:
    80 obstacle rows and 80 slacks of a QP of n = 283, m = 523). A count the scenario's
    ``[controller]`` ``table`` sets itself is kept. Neighbours that fall silent in the
    runtime become obstacles; ``sims.world.with_silent_slots`` gives them slots there.

    Neighbour slots beyond M - 1 are kept: fitting them too moves the closed loops that
    OSQP's inexact iterates decide (docs/benchmarks.md, "QP slots fitted to the scenario").

    Parameters
    ----------
    controller : the configuration as parsed
    robots, obstacles : the scenario's robot and obstacle counts
    table : the scenario's ``[controller]`` table, or None (nothing set)
    """
    table = table or {}
    changes: dict = {}
    if "max_obstacles" not in table and controller.max_obstacles > obstacles:
        changes["max_obstacles"] = obstacles
    if robots == 1 and "max_neighbours" not in table.get("avoidance", {}):
        changes["avoidance"] = replace(controller.avoidance, max_neighbours=0)
    return replace(controller, **changes) if changes else controller


RANDOM_SPACING = 1.0  # m between any two starts, and between any two goals
_RANDOM_ATTEMPTS = 200  # rejection-sampling rounds before a density counts as too high


def _scatter(rng: np.random.Generator, count: int, side: float, spacing: float, what: str):
    """``count`` points uniform in [0, side]^2, pairwise at least ``spacing`` apart
    (vectorised dart throwing: each round draws a batch and keeps the darts that fit)."""
    points = np.zeros((0, 2))
    for _ in range(_RANDOM_ATTEMPTS):
        if len(points) == count:
            return points
        for p in rng.uniform(0.0, side, (4 * count, 2)):
            if len(points) == count:
                break
            if len(points) == 0 or np.min(np.hypot(*(points - p).T)) >= spacing:
                points = np.vstack([points, p])
    if len(points) < count:
        raise ConfigError(
            "density",
            f"too high to place {count} {what} {spacing} m apart in a {side:.2f} m square "
            f"(placed {len(points)}); give a larger --density",
        )
    return points


def random_scenario(
    robots: int = 8, density: float = 4.0, seed: int = 0, obstacles: int = 0
) -> Scenario:
    """Random start-to-goal transitions (Luis et al. 2020's benchmark, in 2-D).

    Parameters
    ----------
    robots : robot count M (>= 1)
    density : square metres per robot (> 0): starts and goals are uniform in the square of
        area M x density, each set pairwise at least 1.0 m apart
    seed : the instance; the same seed gives the same scenario
    obstacles : static circular obstacles K (>= 0), radius 0.3-0.6 m, placed uniformly
        where they keep every start and goal 0.2 m outside their keep-out circle

    Headings are uniform in (-pi, pi], start and goal alike.
    """
    from sqp_formation.validation import integer

    M = integer("robots", robots, minimum=1, maximum=MAX_ROBOTS)
    K = integer("obstacles", obstacles, minimum=0, maximum=MAX_OBSTACLES)
    if isinstance(density, bool) or not isinstance(density, int | float) or not density > 0:
        raise ConfigError("density", f"must be a positive number (m^2 per robot), got {density!r}")
    if not density <= MAX_DENSITY:  # inf, or a square too large to sample in
        raise ConfigError("density", f"at most {MAX_DENSITY:g} m^2 per robot, got {density!r}")
    seed = integer("seed", seed, minimum=0)
    rng = np.random.default_rng(seed)
    side = math.sqrt(M * density)
    starts = _scatter(rng, M, side, RANDOM_SPACING, "starts")
    goals = _scatter(rng, M, side, RANDOM_SPACING, "goals")
    headings = rng.uniform(-math.pi, math.pi, (2, M))
    controller = ControllerConfig()
    keep_out = controller.robot.safety_radius + 0.2
    ends = np.vstack([starts, goals])
    placed: list[Obstacle] = []
    for _ in range(_RANDOM_ATTEMPTS * max(K, 1)):
        if len(placed) == K:
            break
        centre, radius = rng.uniform(0.0, side, 2), float(rng.uniform(0.3, 0.6))
        if np.min(np.hypot(*(ends - centre).T)) < radius + keep_out:
            continue
        if any(math.dist(centre, o.position) < radius + o.radius for o in placed):
            continue
        placed.append(Obstacle((float(centre[0]), float(centre[1])), radius))
    if len(placed) < K:
        raise ConfigError("obstacles", f"could place only {len(placed)} of {K} obstacles")
    specs = [
        RobotSpec((*map(float, s), float(hs)), (*map(float, g), float(hg)))
        for s, g, hs, hg in zip(starts, goals, headings[0], headings[1], strict=True)
    ]
    _check_geometry(specs, placed, controller)
    controller = fitted_slots(controller, M, K)
    longest = float(np.max(np.hypot(*(goals - starts).T)))
    return Scenario(
        name="random",
        description=(
            f"{M} robots, random starts and goals at {density:g} m^2 per robot "
            f"({side:.2f} m square), {K} obstacles, seed {seed}"
        ),
        robots=tuple(specs),
        obstacles=tuple(placed),
        controller=controller,
        duration=longest / 0.4 + 20.0,
    )


def pentagon_scenario(seed: int = 0, dropout: bool = False) -> Scenario:
    """Five robots from seeded random starts in [-5, -2] x [-1.5, 1.5] (at least 0.9 m
    apart) form a regular pentagon with 1.5 m edges centred at (4, 0) (thesis Fig. 5.6);
    with ``dropout`` robot 2 leaves at t = 6 s and the other four close up."""
    rng = np.random.default_rng(seed)
    starts: list[np.ndarray] = []
    while len(starts) < 5:
        p = rng.uniform([-5.0, -1.5], [-2.0, 1.5])
        if all(np.hypot(*(p - q)) >= 0.9 for q in starts):
            starts.append(p)
    table = {
        "name": "dropout" if dropout else "pentagon",
        "description": "pentagon formation from random starts"
        + (", robot 2 leaves at t = 6 s" if dropout else ""),
        "duration": 60.0,
        "robots": [{"start": [float(p[0]), float(p[1]), 0.0]} for p in starts],
        "formation": {"shape": "pentagon", "scale": 1.5, "goal": [4.0, 0.0], "orientation": 0.0},
    }
    if dropout:
        table["events"] = [{"time": 6.0, "kind": "remove", "robot": 2}]
    return parse_scenario(table)


GENERATED = {
    "circle": circle_scenario,
    "pentagon": lambda robots=None: pentagon_scenario(0),
    "dropout": lambda robots=None: pentagon_scenario(0, dropout=True),
}


def load_scenario(
    name_or_path: str,
    robots: int | None = None,
    density: float | None = None,
    seed: int | None = None,
    obstacles: int | None = None,
) -> Scenario:
    """Load a built-in scenario by name, or a scenario file by path.

    ``robots`` is the robot count of a generated scenario (``circle``, ``random``);
    ``density`` (m^2 per robot), ``seed`` (the instance) and ``obstacles`` (count) are
    ``random``'s. Other scenarios reject them.
    """
    family = {"density": density, "seed": seed, "obstacles": obstacles}
    if name_or_path == "random":
        given = {k: v for k, v in family.items() if v is not None}
        return random_scenario(8 if robots is None else robots, **given)
    for key, value in family.items():
        if value is not None:
            raise ConfigError(key, "only the random scenario takes it")
    if name_or_path == "circle":
        return circle_scenario(8 if robots is None else robots)
    if robots is not None:
        raise ConfigError("robots", "only circle and random take a robot count")
    if name_or_path in GENERATED:
        return GENERATED[name_or_path]()
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError("scenario", f"no such scenario file: {name_or_path}")
        text = read_text("scenario", path)
    elif name_or_path in builtin_names():
        text = (SCENARIO_DIR / f"{name_or_path}.toml").read_text()
    else:
        raise ConfigError(
            "scenario",
            f"unknown scenario {name_or_path!r} (built-in: {', '.join(builtin_names())})",
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError("scenario", f"not valid TOML: {err}") from None
    return parse_scenario(data, default_name=path.stem)


def _dataclass_from(kind, data, where: str):
    """Build a config dataclass from a table, naming unknown keys and bad values."""
    if not isinstance(data, dict):
        raise ConfigError(where, f"expected a table, got {data!r}")
    known = {f.name for f in fields(kind)}
    for key in data:
        if key not in known:
            raise ConfigError(f"{where}.{key}", f"unknown key (known: {', '.join(sorted(known))})")
    for f in fields(kind):
        if f.default is MISSING and f.default_factory is MISSING and f.name not in data:
            raise ConfigError(f"{where}.{f.name}", "missing")
    try:
        return kind(**data)
    except ConfigError as err:
        raise ConfigError(f"{where}.{err.field}", err.problem) from None


def _assign(config, path: list[str], value):
    """``config`` (a frozen dataclass) with the field at ``path`` set to ``value``; the
    dataclasses validate it. ``ControllerConfig``'s MPC fields are reached without a
    section name, as in a scenario file."""
    if isinstance(config, ControllerConfig) and path[0] in {f.name for f in fields(MPCConfig)}:
        if path[0] == "map_bounds":
            raise ConfigError(path[0], "set the map in the scenario file")
        return replace(config, mpc=_assign(config.mpc, path, value))
    known = {f.name for f in fields(config)}
    name = path[0]
    if name not in known:
        raise ConfigError(name, f"unknown key (known: {', '.join(sorted(known))})")
    current = getattr(config, name)
    if len(path) > 1:
        if not is_dataclass(current):
            raise ConfigError(name, "has no fields")
        return replace(config, **{name: _assign(current, path[1:], value)})
    if is_dataclass(current):
        raise ConfigError(name, "is a section: name one of its fields")
    return replace(config, **{name: value})


def parse_controller(data: dict, map_bounds) -> ControllerConfig:
    """Build a ControllerConfig from the ``[controller]`` table."""
    where = "controller"
    if not isinstance(data, dict):
        raise ConfigError(where, f"expected a table, got {data!r}")
    mpc_keys = {f.name for f in fields(MPCConfig)}
    top = {"max_obstacles"}
    parts: dict = {}
    mpc_data = {}
    for key, value in data.items():
        if key in _CONTROLLER_SECTIONS:
            parts[key] = _dataclass_from(_CONTROLLER_SECTIONS[key], value, f"{where}.{key}")
        elif key == "relaxation":
            if not isinstance(value, dict):
                raise ConfigError(f"{where}.relaxation", f"expected a table, got {value!r}")
            classes = {}
            for cls, table in value.items():
                if cls not in {f.name for f in fields(RelaxationConfig)}:
                    raise ConfigError(f"{where}.relaxation.{cls}", "unknown constraint class")
                classes[cls] = _dataclass_from(Relaxation, table, f"{where}.relaxation.{cls}")
            parts["relaxation"] = RelaxationConfig(**classes)
        elif key in mpc_keys and key != "map_bounds":
            mpc_data[key] = value
        elif key in top:
            parts[key] = value
        else:
            raise ConfigError(f"{where}.{key}", "unknown key")
    if map_bounds is not None:
        mpc_data["map_bounds"] = map_bounds
    parts["mpc"] = _dataclass_from(MPCConfig, mpc_data, where)
    try:
        return ControllerConfig(**parts)
    except ConfigError as err:
        raise ConfigError(f"{where}.{err.field}", err.problem) from None


def parse_scenario(data: dict, default_name: str = "scenario") -> Scenario:
    """Validate a scenario table (as read from TOML) and build the Scenario."""
    for key in data:
        if key not in _TOP_KEYS:
            raise ConfigError(key, f"unknown key (known: {', '.join(sorted(_TOP_KEYS))})")
    name = data.get("name", default_name)
    if not isinstance(name, str):
        raise ConfigError("name", f"expected a string, got {name!r}")
    description = data.get("description", "")
    duration = positive("duration", data.get("duration", 40.0))
    tolerance = positive("goal_tolerance", data.get("goal_tolerance", 0.1))

    map_bounds = None
    if "map" in data:
        table = data["map"]
        if not isinstance(table, dict) or set(table) - {"x", "y"} or len(table) != 2:
            raise ConfigError("map", "expected a table with keys x and y, each [min, max]")
        map_bounds = (
            tuple(table["x"]) if isinstance(table["x"], list) else table["x"],
            tuple(table["y"]) if isinstance(table["y"], list) else table["y"],
        )
    controller = parse_controller(data.get("controller", {}), map_bounds)
    nx = 3 if controller.mpc.model == "polar" else 2

    robots_data = data.get("robots")
    if not isinstance(robots_data, list) or not robots_data:
        raise ConfigError("robots", "need at least one [[robots]] entry with start and goal")
    formation = None
    if "formation" in data:
        formation = parse_formation(data["formation"], len(robots_data))
    events = parse_events(data.get("events", []), len(robots_data))
    if events and formation is None:
        raise ConfigError("events", "events need a [formation]")
    robots = []
    for i, entry in enumerate(robots_data):
        where = f"robots[{i}]"
        if not isinstance(entry, dict):
            raise ConfigError(where, "expected a table with start and goal")
        for key in entry:
            if key not in ("start", "goal"):
                raise ConfigError(f"{where}.{key}", "unknown key (known: goal, start)")
        group_goal = formation is not None and formation.goal is not None
        for key in ("start", "goal"):
            if key not in entry and not (key == "goal" and group_goal):
                raise ConfigError(f"{where}.{key}", "missing")
        start = vector(f"{where}.start", entry["start"], nx)
        # with a formation goal the slot goals are planned at run time
        goal = vector(f"{where}.goal", entry["goal"], nx) if "goal" in entry else start
        robots.append(RobotSpec(start=start, goal=goal))

    obstacles = []
    obstacles_data = data.get("obstacles", [])
    if not isinstance(obstacles_data, list):
        raise ConfigError(
            "obstacles", f"expected [[obstacles]] tables, got {type(obstacles_data).__name__}"
        )
    for i, entry in enumerate(obstacles_data):
        where = f"obstacles[{i}]"
        obstacles.append(_dataclass_from(Obstacle, entry, where))

    _check_geometry(robots, obstacles, controller)
    controller = fitted_slots(controller, len(robots), len(obstacles), data.get("controller", {}))
    if formation is not None and controller.formation.max_neighbours == 0:
        form = replace(controller.formation, max_neighbours=min(len(robots) - 1, 6))
        controller = replace(controller, formation=form)
    return Scenario(
        name=name,
        description=str(description),
        robots=tuple(robots),
        obstacles=tuple(obstacles),
        controller=controller,
        duration=duration,
        goal_tolerance=tolerance,
        formation=formation,
        events=events,
    )


def _check_geometry(robots, obstacles, controller: ControllerConfig) -> None:
    """Starts and goals outside static obstacles, starts apart, all inside the map."""
    r_robot = controller.robot.radius
    for i, robot in enumerate(robots):
        for key in ("start", "goal"):
            p = getattr(robot, key)
            for j, ob in enumerate(obstacles):
                if ob.velocity != (0.0, 0.0) and key == "goal":
                    continue
                centre_distance = math.dist(p[:2], ob.position)
                if centre_distance < ob.radius + r_robot:
                    raise ConfigError(
                        f"robots[{i}].{key}",
                        f"inside obstacles[{j}] (centre distance {centre_distance:.3f} m < "
                        f"radius {ob.radius} m + robot radius {r_robot} m)",
                    )
            bounds = controller.mpc.map_bounds
            if bounds is not None:
                for axis, (lo, hi) in zip("xy", bounds, strict=True):
                    value = p["xy".index(axis)]
                    if not lo <= value <= hi:
                        raise ConfigError(
                            f"robots[{i}].{key}",
                            f"{axis} = {value} is outside the map [{lo}, {hi}]",
                        )
    for i in range(len(robots)):
        for j in range(i):
            d = math.dist(robots[i].start[:2], robots[j].start[:2])
            if d < 2.0 * r_robot:
                raise ConfigError(
                    f"robots[{i}].start",
                    f"overlaps robots[{j}].start (distance {d:.3f} m < 2 robot radii)",
                )

"""What a sweep runs: grids of scenario × method × horizon × noise × seed (sweep files).

A sweep file is TOML with an optional ``name`` and one or more ``[[grid]]`` tables, each a
Cartesian product::

    name = "quick"
    [[grid]]
    scenarios = ["swap2", "swap4"]          # built-in names or scenario files
    methods = ["position", "full", "exp2"]  # see METHODS
    horizons = [20, 40]                     # N; ignored by bvc, which has no prediction
    noise = [0, 1]                          # process-noise levels (sims.noise)
    seeds = 10                              # seeds first_seed .. first_seed + 9
    first_seed = 0                          # optional
    set = { "relaxation.robot.l1_weight" = [200, 2000], "relaxation.robot.mode" = ["soft"] }
    loss = [0.0, 0.3]                       # optional: plan-message loss probability
    delay = [0, 100]                        # optional: plan-message delay (ms)

``set`` (optional) is a settings axis: any controller key that ``--set`` accepts, each with
a list of values, in the Cartesian product with the other axes (one value is a one-value
list). The grid's own axes keep their keys: ``horizon`` and ``avoidance.sharing`` /
``rate`` / ``stride`` belong to ``horizons`` and ``methods``. ``circleM`` (e.g.
``circle16``) is the generated circle scenario with M robots, ``randomM`` (``random32``)
random transitions of M robots at 4 m^2 per robot, one instance per seed (the trial's
seed draws the starts and goals as well as the noise). ``loss`` and ``delay``
(optional) are fault axes: a trial with either nonzero runs the runtime's asynchronous
semantics on its virtual clock (``run --async``: random phases, time-stamped plans, the
faults on the robot-to-robot links, seeded by the trial's seed).

Trials that several grids share run once. A grid lists at most ``MAX_TRIALS`` trials,
and so do the grids together. Every error names the field (``grid[1].methods``,
``grid[0].set.relaxation.robot.l1_weight``, ``grid[0].horizons``) and is raised before any
trial runs: each scenario's configuration is built with every method and horizon of its
grid, and each ``set`` value applied, as a trial builds it.
"""

import itertools
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from sims.noise import LEVELS
from sims.scenario import MAX_SEEDS, builtin_names
from sqp_formation.errors import ConfigError
from sqp_formation.messages import MAX_HORIZON
from sqp_formation.validation import read_text

SWEEP_DIR = Path(__file__).parent / "sweeps"
MAX_TRIALS = 1_000_000
"""Most trials a grid lists, and the grids of a sweep together (before shared trials
merge). The trials are listed in memory before the first starts: a million take about 2.5 s
and 300 MB, and at a second or more each they are 12 days of CPU time, a large cluster's
work. A product of axes each within its own limit goes far beyond that (3e8 trials: a
MemoryError after a minute), so such a grid is refused before anything runs."""

#: method name -> what it means; ``expR`` and ``uniformS`` take any R >= 2, S >= 1
METHODS = {
    "position": "share the current position only",
    "full": "share the complete predicted trajectory",
    "expR": "share the exponentially sampled trajectory, indices 0, 1, R, R², … (e.g. exp2)",
    "uniformS": "share every S-th predicted state (e.g. uniform3)",
    "bvc": "Buffered Voronoi Cell baseline (no prediction, no messages)",
}
_SAMPLED = re.compile(r"^(exp|uniform)(\d+)$")
_GRID_KEYS = (
    "scenarios",
    "methods",
    "horizons",
    "noise",
    "seeds",
    "first_seed",
    "set",
    "loss",
    "delay",
)
_CIRCLE = re.compile(r"^circle(\d+)$")
_RANDOM = re.compile(r"^random(\d+)$")
#: settings the grid's axes own (``horizons``, ``methods``)
_AXIS_KEYS = ("horizon", "avoidance.sharing", "avoidance.rate", "avoidance.stride")


@dataclass(frozen=True)
class Method:
    """A sharing method (or the BVC baseline) as the controller options that select it."""

    name: str
    controller: str = "qp"  # qp or bvc
    sharing: str | None = None
    rate: int | None = None
    stride: int | None = None

    @property
    def has_horizon(self) -> bool:
        return self.controller == "qp"


def parse_method(name: str, where: str = "method") -> Method:
    """The ``Method`` for a name such as ``full``, ``exp2``, ``uniform3`` or ``bvc``."""
    if name == "position":
        return Method(name, sharing="position")
    if name == "full":
        return Method(name, sharing="full")
    if name == "bvc":
        return Method(name, controller="bvc")
    match = _SAMPLED.match(name) if isinstance(name, str) else None
    if match:
        kind, value = match.group(1), int(match.group(2))
        if kind == "exp" and value >= 2:
            return Method(name, sharing="exponential", rate=value)
        if kind == "uniform" and value >= 1:
            return Method(name, sharing="uniform", stride=value)
    raise ConfigError(
        where,
        f"unknown method {name!r} (known: position, full, expR with R >= 2, "
        "uniformS with S >= 1, bvc)",
    )


def setting_text(value) -> str:
    """A setting's value as ``--set`` reads it back (TOML; a string bare when it reads back
    as itself, e.g. ``hard``).

    Parameters
    ----------
    value : a TOML scalar (bool, int, float or str)
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    text = str(value)
    try:
        tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return text
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


@dataclass(frozen=True, order=True)
class Trial:
    """One closed-loop run of the sweep: the unit that is run, recorded and resumed.

    ``settings`` are ``(key, value text)`` pairs given to ``Scenario.with_settings`` (the
    grid's ``set`` axis), sorted by key; empty without one. ``loss`` (probability) and
    ``delay`` (ms) are the plan links' faults of the grid's ``loss`` and ``delay`` axes:
    when either is nonzero the trial runs asynchronously on the runtime's virtual clock
    (``sims.world.run_virtual``, as ``run --async``).
    """

    scenario: str
    method: str
    horizon: int  # 0 for a method without prediction (bvc)
    noise: int
    seed: int
    settings: tuple[tuple[str, str], ...] = ()
    loss: float = 0.0
    delay: float = 0.0

    @property
    def asynchronous(self) -> bool:
        """Whether the trial runs on the runtime's virtual clock (a fault is set)."""
        return bool(self.loss or self.delay)

    @property
    def trial_id(self) -> str:
        base = f"{self.scenario}|{self.method}|N{self.horizon}|noise{self.noise}|seed{self.seed}"
        if self.settings:
            base = f"{base}|{self.settings_text}"
        if self.asynchronous:  # ids of sweeps without faults stay as they were
            base = f"{base}|loss{self.loss:g}|delay{self.delay:g}ms"
        return base

    @property
    def settings_text(self) -> str:
        """The settings as ``key=value`` joined by ``;`` (the results' ``settings`` column)."""
        return ";".join(f"{k}={v}" for k, v in self.settings)

    @property
    def assignments(self) -> list[str]:
        """The settings as ``--set`` arguments, ``KEY=VALUE``."""
        return [f"{k}={v}" for k, v in self.settings]


def load_trial_scenario(name: str, seed: int = 0):
    """The scenario of a trial: a built-in name, a file, ``circleM`` (the circle with M
    robots) or ``randomM`` (random transitions of M robots at the default density, the
    instance drawn from ``seed``; ``random`` is ``random8``).

    Parameters
    ----------
    name : the grid's scenario entry
    seed : the trial's seed (``randomM``'s instance; the other scenarios ignore it)
    """
    from sims.scenario import load_scenario

    if not Path(name).is_file():
        match = _CIRCLE.match(name)
        if match:
            return load_scenario("circle", robots=int(match.group(1)))
        match = _RANDOM.match(name)
        if match or name == "random":
            robots = int(match.group(1)) if match else None
            return load_scenario("random", robots=robots, seed=seed)
    return load_scenario(name)


@dataclass(frozen=True)
class Grid:
    """One Cartesian block of a sweep."""

    scenarios: tuple[str, ...]
    methods: tuple[str, ...]
    horizons: tuple[int, ...]
    noise: tuple[int, ...]
    seeds: int
    first_seed: int = 0
    settings: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (key, value texts), by key
    loss: tuple[float, ...] = (0.0,)
    delay: tuple[float, ...] = (0.0,)  # ms

    @property
    def size(self) -> int:
        """How many trials the grid lists (``len(self.trials())``, without listing them)."""
        runs = sum(len(self.horizons) if parse_method(m).has_horizon else 1 for m in self.methods)
        settings = math.prod(len(values) for _, values in self.settings)
        faults = len(self.loss) * len(self.delay)
        return len(self.scenarios) * runs * settings * faults * len(self.noise) * self.seeds

    def setting_combinations(self) -> list[tuple[tuple[str, str], ...]]:
        """Every combination of the ``set`` axis, as ``Trial.settings``."""
        keys = [k for k, _ in self.settings]
        return [
            tuple(zip(keys, combo, strict=True))
            for combo in itertools.product(*(values for _, values in self.settings))
        ]

    def trials(self) -> list[Trial]:
        out = []
        for scenario in self.scenarios:
            for name in self.methods:
                method = parse_method(name)
                for horizon in self.horizons if method.has_horizon else (0,):
                    for settings in self.setting_combinations():
                        for loss, delay in itertools.product(self.loss, self.delay):
                            for level in self.noise:
                                for seed in range(self.first_seed, self.first_seed + self.seeds):
                                    out.append(
                                        Trial(
                                            scenario,
                                            name,
                                            horizon,
                                            level,
                                            seed,
                                            settings,
                                            loss,
                                            delay,
                                        )
                                    )
        return out


@dataclass(frozen=True)
class Sweep:
    """A named union of grids."""

    name: str
    grids: tuple[Grid, ...]

    def __post_init__(self):
        for i, grid in enumerate(self.grids):
            _check_size(grid, f"grid[{i}]")
        total = sum(grid.size for grid in self.grids)
        if total > MAX_TRIALS:
            raise ConfigError(
                "grid",
                f"the {len(self.grids)} grids list {total} trials together, at most "
                f"{MAX_TRIALS}: split the sweep",
            )

    def trials(self) -> list[Trial]:
        """Every distinct trial, in grid order (the order they are started)."""
        seen: dict[Trial, None] = {}
        for grid in self.grids:
            for trial in grid.trials():
                seen.setdefault(trial, None)
        return list(seen)


def _check_size(grid: Grid, where: str) -> None:
    """A ConfigError naming ``where`` if ``grid`` lists more than ``MAX_TRIALS`` trials."""
    size = grid.size
    if size > MAX_TRIALS:
        raise ConfigError(
            where,
            f"{size} trials (scenarios x methods and horizons x set values x loss x delay x "
            f"noise x seeds), at most {MAX_TRIALS}: split it or give fewer values",
        )


def builtin_sweeps() -> list[str]:
    return sorted(p.stem for p in SWEEP_DIR.glob("*.toml"))


def load_sweep(name_or_path: str) -> Sweep:
    """A built-in sweep (``full``, ``quick``) or a sweep file."""
    path = Path(name_or_path)
    if not path.is_file():
        if name_or_path in builtin_sweeps():
            path = SWEEP_DIR / f"{name_or_path}.toml"
        else:
            raise ConfigError(
                "sweep",
                f"no such sweep file or built-in sweep: {name_or_path!r} "
                f"(built-in: {', '.join(builtin_sweeps())})",
            )
    try:
        data = tomllib.loads(read_text("sweep", path))
    except tomllib.TOMLDecodeError as err:
        raise ConfigError("sweep", f"{path}: not valid TOML: {err}") from None
    return parse_sweep(data, default_name=path.stem)


def parse_sweep(data: dict, default_name: str = "sweep") -> Sweep:
    """Validate a sweep table (see the module docstring) into a ``Sweep``."""
    for key in data:
        if key not in ("name", "grid"):
            raise ConfigError(key, "unknown key (known: name, grid)")
    name = data.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ConfigError("name", f"expected a non-empty string, got {name!r}")
    tables = data.get("grid")
    if not isinstance(tables, list) or not tables:
        raise ConfigError("grid", "expected one or more [[grid]] tables")
    return Sweep(name, tuple(parse_grid(t, f"grid[{i}]") for i, t in enumerate(tables)))


def parse_grid(table: dict, where: str = "grid") -> Grid:
    """Validate one ``[[grid]]`` table."""
    if not isinstance(table, dict):
        raise ConfigError(where, f"expected a table, got {table!r}")
    for key in table:
        if key not in _GRID_KEYS:
            raise ConfigError(f"{where}.{key}", f"unknown key (known: {', '.join(_GRID_KEYS)})")
    for key in ("scenarios", "methods", "noise", "seeds"):
        if key not in table:
            raise ConfigError(f"{where}.{key}", "missing")
    scenarios = _list(table, "scenarios", str, where)
    known = set(builtin_names())
    loaded = []
    for s in scenarios:
        generated = _CIRCLE.match(s) or _RANDOM.match(s)
        if s not in known and not Path(s).is_file() and not generated:
            raise ConfigError(
                f"{where}.scenarios",
                f"unknown scenario {s!r} (built-in: {', '.join(sorted(known))}, circleM "
                "for M robots on the circle, randomM for random transitions of M robots, "
                "or a file)",
            )
        try:  # a file or a robot count it cannot make fails here, before any trial runs
            loaded.append(load_trial_scenario(s))
        except ConfigError as err:
            raise ConfigError(f"{where}.scenarios", f"{s}: {err}") from None
    methods = _list(table, "methods", str, where)
    for m in methods:
        parse_method(m, f"{where}.methods")
    needs_horizon = any(parse_method(m).has_horizon for m in methods)
    if needs_horizon and "horizons" not in table:
        raise ConfigError(f"{where}.horizons", "missing (needed by the MPC methods)")
    horizons = _list(table, "horizons", int, where) if "horizons" in table else (0,)
    if needs_horizon and any(n < 1 for n in horizons):
        raise ConfigError(f"{where}.horizons", f"each must be >= 1, got {list(horizons)}")
    if needs_horizon and any(n > MAX_HORIZON for n in horizons):
        raise ConfigError(
            f"{where}.horizons",
            f"each must be <= {MAX_HORIZON} (a message's prediction indices are u16), "
            f"got {list(horizons)}",
        )
    _check_methods(loaded, scenarios, methods, horizons, where)
    noise = _list(table, "noise", int, where)
    if any(level not in LEVELS for level in noise):
        raise ConfigError(f"{where}.noise", f"each must be one of {list(LEVELS)}, got {noise}")
    seeds = _integer(table, "seeds", where, minimum=1)
    if seeds > MAX_SEEDS:
        raise ConfigError(f"{where}.seeds", f"at most {MAX_SEEDS}, got {seeds}")
    first = _integer(table, "first_seed", where, minimum=0) if "first_seed" in table else 0
    settings = (
        parse_settings(table["set"], scenarios, f"{where}.set", loaded=loaded)
        if "set" in table
        else ()
    )
    loss = _faults(table, "loss", where, upper=1.0) if "loss" in table else (0.0,)
    delay = _faults(table, "delay", where) if "delay" in table else (0.0,)
    return Grid(scenarios, methods, horizons, noise, seeds, first, settings, loss, delay)


def _check_methods(loaded, scenarios, methods, horizons, where: str) -> None:
    """Build each scenario's configuration with every method and horizon of the grid, as a
    trial does (``Scenario.with_overrides``), so what a trial would refuse is refused here,
    naming ``where.horizons`` (or ``where.methods``)."""
    for name, scenario in zip(scenarios, loaded, strict=True):
        for m in methods:
            method = parse_method(m)
            if not method.has_horizon:
                continue
            for horizon in horizons:
                try:
                    scenario.with_overrides(
                        horizon=horizon,
                        sharing=method.sharing,
                        rate=method.rate,
                        stride=method.stride,
                    )
                except ConfigError as err:
                    field = "horizons" if err.field.endswith("horizon") else "methods"
                    raise ConfigError(
                        f"{where}.{field}", f"{name}, {m}, N = {horizon}: {err}"
                    ) from None


def _faults(table: dict, key: str, where: str, upper: float | None = None) -> tuple:
    """A fault axis: ``loss`` probabilities in [0, 1) or ``delay`` in ms (>= 0)."""
    values = table[key]
    values = values if isinstance(values, list) else [values]
    ok = bool(values) and all(
        isinstance(v, int | float) and not isinstance(v, bool) and 0 <= v < (upper or math.inf)
        for v in values
    )
    if not ok:
        bound = "in [0, 1)" if upper else ">= 0 (ms)"
        raise ConfigError(f"{where}.{key}", f"expected a list of numbers {bound}, got {values!r}")
    return tuple(dict.fromkeys(float(v) for v in values))


def parse_settings(
    table, scenarios, where: str = "set", separator: str = ".", loaded=None
) -> tuple:
    """Validate a settings axis ``{KEY: [values]}`` against every scenario it applies to.

    Each value is applied alone with ``Scenario.with_settings`` to each scenario, so an
    unknown key or a bad value is found here, before any trial runs.

    Parameters
    ----------
    table : key (as ``--set`` names it) -> a value or a non-empty list of values
    scenarios : the grid's scenarios (names or files)
    where : the field's name in errors
    separator : between ``where`` and the key in errors (``"."``, or ``" "`` for a flag)
    loaded : the scenarios as loaded (``load_trial_scenario``), or None to load them here

    Returns
    -------
    ``((key, (value texts, ...)), ...)`` sorted by key, duplicates dropped.
    """
    if not isinstance(table, dict) or not table:
        raise ConfigError(where, f"expected a table of KEY = [values], got {table!r}")
    if loaded is None:
        loaded = [load_trial_scenario(s) for s in scenarios]
    out = []
    for key in sorted(table):
        field = f"{where}{separator}{key}"
        if key in _AXIS_KEYS:
            raise ConfigError(field, "is a grid axis: use horizons / methods")
        values = table[key]
        if not isinstance(values, list):
            values = [values]
        if not values:
            raise ConfigError(field, "empty list of values")
        texts = []
        for value in values:
            if isinstance(value, list | dict):
                raise ConfigError(field, f"expected a list of scalar values, got {value!r}")
            text = setting_text(value)
            for scenario in loaded:
                try:
                    scenario.with_settings([f"{key}={text}"])
                except ConfigError as err:
                    raise ConfigError(field, f"value {text}: {err.problem}") from None
            texts.append(text)
        out.append((key, tuple(dict.fromkeys(texts))))
    return tuple(out)


def _list(table: dict, key: str, kind: type, where: str) -> tuple:
    value = table[key]
    if isinstance(value, kind) and not isinstance(value, bool):
        value = [value]
    if (
        not isinstance(value, list)
        or not value
        or any(isinstance(v, bool) or not isinstance(v, kind) for v in value)
    ):
        raise ConfigError(
            f"{where}.{key}", f"expected a non-empty list of {kind.__name__}, got {value!r}"
        )
    return tuple(dict.fromkeys(value))


def _integer(table: dict, key: str, where: str, minimum: int) -> int:
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{where}.{key}", f"expected an integer >= {minimum}, got {value!r}")
    return value

"""Upper and lower limits on inputs that would otherwise exhaust memory, overflow the QP or
fly into the ceiling: each is a ConfigError naming the field, one line and exit status 2
from the CLI, before anything runs or is written."""

from pathlib import Path

import pytest

from sims.scenario import RobotSpec, load_scenario, parse_scenario
from sims.sweep_spec import MAX_TRIALS, builtin_sweeps, load_sweep, parse_sweep
from sqp_formation.config import (
    MAX_SLOT_ROWS,
    MAX_SLOTS,
    MAX_SPEED,
    MIN_SPEED_FLOOR,
    AvoidanceConfig,
    ControllerConfig,
    FormationConfig,
    MPCConfig,
)
from sqp_formation.crazyflie.flight import MAX_HEIGHT, FlightConfig
from sqp_formation.errors import ConfigError
from sqp_formation.messages import MAX_HORIZON
from tests.test_cli import cli, error_line

ROOT = Path(__file__).resolve().parent.parent


# -- QP slots ---------------------------------------------------------------------------
SLOT_KEYS = ("max_obstacles", "avoidance.max_neighbours", "formation.max_neighbours")


@pytest.mark.parametrize("key", SLOT_KEYS)
def test_slot_counts_above_max_slots_are_refused_naming_the_key(key):
    scenario = load_scenario("swap2")
    for value in (MAX_SLOTS + 1, 100_000_000):
        with pytest.raises(ConfigError, match=rf"^--set {key}: must be <= {MAX_SLOTS}, got"):
            scenario.with_settings([f"{key}={value}"])
    kept = scenario.with_settings([f"{key}={MAX_SLOTS}"]).controller
    section, _, name = key.rpartition(".")
    assert getattr(getattr(kept, section) if section else kept, name) == MAX_SLOTS


def test_slot_limits_hold_for_the_dataclasses_too():
    for build in (
        lambda n: ControllerConfig(max_obstacles=n),
        lambda n: AvoidanceConfig(max_neighbours=n),
        lambda n: FormationConfig(max_neighbours=n),
    ):
        build(MAX_SLOTS)
        with pytest.raises(ConfigError, match="max_"):
            build(MAX_SLOTS + 1)


def test_a_scenario_file_with_too_many_slots_is_refused_naming_its_field():
    table = {
        "robots": [{"start": [0.0, 0.0, 0.0], "goal": [1.0, 0.0, 0.0]}],
        "controller": {"max_obstacles": 100_000_000},
    }
    with pytest.raises(ConfigError, match=r"^controller\.max_obstacles: must be <= 1024"):
        parse_scenario(table)


def test_run_with_too_many_slots_is_one_line_exit_2():
    out = cli("run", "swap2", "--set", f"avoidance.max_neighbours={MAX_SLOTS + 1}")
    assert error_line(out).endswith(
        f"--set avoidance.max_neighbours: must be <= {MAX_SLOTS}, got {MAX_SLOTS + 1}"
    )


# -- sweep grids ------------------------------------------------------------------------
def _grid(**axes) -> dict:
    grid = {"scenarios": ["swap2"], "methods": ["full"], "horizons": [20], "noise": [0]}
    return {"name": "s", "grid": [{**grid, "seeds": 1, **axes}]}


def test_a_grid_of_more_than_max_trials_is_refused_naming_the_grid():
    # 100 x 300 x 10000 = 3e8 trials, each axis within its own limit
    big = _grid(loss=[i / 200 for i in range(100)], delay=list(range(300)), seeds=10_000)
    with pytest.raises(ConfigError, match=r"^grid\[0\]: 300000000 trials .* at most 1000000"):
        parse_sweep(big)


def test_a_grid_of_max_trials_is_accepted_and_counted_without_listing():
    exact = parse_sweep(_grid(loss=[i / 200 for i in range(100)], seeds=10_000))
    assert exact.grids[0].size == MAX_TRIALS


def test_grids_that_together_list_more_than_max_trials_are_refused():
    half = _grid(loss=[i / 200 for i in range(60)], seeds=10_000)["grid"][0]
    other = {**half, "first_seed": 10_000}
    with pytest.raises(ConfigError, match=r"^grid: the 2 grids list 1200000 trials together"):
        parse_sweep({"grid": [half, other]})


def test_a_tune_sweep_of_more_than_max_trials_is_refused():
    from sims.tune import tune_sweep

    speeds = [round(0.1 + 0.001 * i, 3) for i in range(101)]  # 101 x 10000 seeds
    with pytest.raises(ConfigError, match=r"^grid\[0\]: 1010000 trials .* at most 1000000"):
        tune_sweep(["swap2"], {"v_max": speeds}, 10_000, [0], 0)


def test_grid_size_is_the_number_of_trials_it_lists():
    table = _grid(
        scenarios=["swap2", "obstacle"],
        methods=["full", "exp2", "bvc"],
        horizons=[10, 20],
        noise=[0, 1],
        seeds=3,
        set={"relaxation.robot.l1_weight": [200, 2000]},
        loss=[0.0, 0.1],
    )
    grid = parse_sweep(table).grids[0]
    assert grid.size == len(grid.trials()) == 2 * (2 + 2 + 1) * 2 * 2 * 2 * 3
    for name in builtin_sweeps():
        for grid in load_sweep(name).grids:
            assert grid.size == len(grid.trials()) <= MAX_TRIALS, name


def test_a_horizon_a_trial_would_refuse_is_refused_when_the_sweep_is_parsed():
    with pytest.raises(ConfigError, match=rf"^grid\[0\]\.horizons: each must be <= {MAX_HORIZON}"):
        parse_sweep(_grid(horizons=[20, MAX_HORIZON + 1]))
    parse_sweep(_grid(horizons=[MAX_HORIZON]))  # the longest a message carries
    parse_sweep(_grid(methods=["bvc"], horizons=[MAX_HORIZON + 1]))  # bvc has no horizon


def test_sweep_flags_with_a_bad_horizon_exit_2_and_write_nothing(tmp_path):
    results = tmp_path / "x.csv"
    out = cli(
        *("sweep", "--scenarios", "swap2", "--methods", "full", "--horizons", "70000"),
        *("--seeds", "1", "--workers", "1", "--no-progress", "--results", str(results)),
    )
    assert error_line(out).endswith(
        "grid[0].horizons: each must be <= 65535 (a message's "
        "prediction indices are u16), got [70000]"
    )
    assert not results.exists()


@pytest.mark.parametrize("command", ["sweep", "tune"])
def test_a_sweep_file_with_a_bad_horizon_exits_2_and_writes_nothing(tmp_path, command):
    path = tmp_path / "h.toml"
    path.write_text(
        '[[grid]]\nscenarios = ["swap2"]\nmethods = ["full"]\nhorizons = [20, 70000]\n'
        "noise = [0]\nseeds = 1\n"
    )
    results = tmp_path / "x.csv"
    args = [str(path)] if command == "sweep" else ["--sweep", str(path), "--no-plot"]
    out = cli(command, *args, "--workers", "1", "--results", str(results))
    assert "grid[0].horizons: each must be <= 65535" in error_line(out)
    assert not results.exists()


# -- the single integrator on built-in scenarios ------------------------------------------
def test_single_integrator_drops_the_headings_of_a_scenario():
    polar = load_scenario("swap2")
    planar = polar.with_settings(['model="single_integrator"'])
    assert planar.controller.mpc.model == "single_integrator"
    assert [r.start for r in planar.robots] == [r.start[:2] for r in polar.robots]
    assert [r.goal for r in planar.robots] == [r.goal[:2] for r in polar.robots]
    # and back is refused: there is no heading to give the robots
    with pytest.raises(ConfigError, match=r"^--set model: 'polar' needs \(x, y, theta\)"):
        planar.with_settings(['model="polar"'])
    assert planar.robots[0] == RobotSpec(polar.robots[0].start[:2], polar.robots[0].goal[:2])


@pytest.mark.parametrize("name", ["obstacle", "narrow_passage", "dropout"])
def test_single_integrator_runs_obstacles_the_map_and_formation_events(name):
    from sims.simulator import simulate

    scenario = load_scenario(name).with_settings(['model="single_integrator"'])
    log = simulate(scenario)
    assert log.reached_step is not None
    assert log.states.shape[-1] == 2


def test_polar_on_a_planar_scenario_file_is_refused_naming_model():
    table = {
        "robots": [{"start": [0.0, 0.0], "goal": [1.0, 0.0]}],
        "controller": {"model": "single_integrator"},
    }
    scenario = parse_scenario(table)
    with pytest.raises(ConfigError, match=r"^--set model: .*the scenario's are \(x, y\)"):
        scenario.with_settings(["model=polar"])


@pytest.mark.parametrize("command", ["run", "compare"])
def test_single_integrator_on_a_builtin_scenario_runs_from_the_cli(command):
    out = cli(command, "swap2", "--set", 'model="single_integrator"')
    assert out.returncode == 0, out.stderr
    assert "Traceback" not in out.stderr


def test_a_horizon_times_the_slots_above_max_slot_rows_is_refused():
    """Each class is within MAX_SLOTS, but N multiplies them (N = 2000 with 1024 obstacle
    slots: 3.7 GB and 6 s per step; N = 65535 cannot be allocated)."""
    scenario = load_scenario("swap2")  # 4 neighbour slots, no formation slots
    at_limit = scenario.with_settings(["max_obstacles=1020", "horizon=1024"]).controller
    assert at_limit.mpc.horizon * (at_limit.max_obstacles + 4) == MAX_SLOT_ROWS
    with pytest.raises(
        ConfigError, match=rf"^--set horizon: 1025 steps x 1024 slots .* at most {MAX_SLOT_ROWS}"
    ):
        scenario.with_settings(["max_obstacles=1020", "horizon=1025"])


def test_a_horizon_of_65535_with_1024_obstacle_slots_is_one_line_exit_2():
    line = error_line(cli("run", "swap2", "--set", "horizon=65535", "--set", "max_obstacles=1024"))
    assert "--set max_obstacles: 65535 steps x 1028 slots" in line


# -- flight height ----------------------------------------------------------------------
def test_a_flight_height_above_max_height_is_refused_naming_height():
    assert FlightConfig(height=MAX_HEIGHT).height == MAX_HEIGHT
    for height in (MAX_HEIGHT + 0.01, 1e9):
        with pytest.raises(ConfigError, match=rf"^height: must be <= {MAX_HEIGHT:g} m"):
            FlightConfig(height=height)


def test_fly_with_a_height_of_1e9_is_one_line_exit_2():
    swarm = ROOT / "sims" / "crazyflies" / "virtual4.yaml"
    out = cli(
        "fly", "swap4", "--crazyflies", str(swarm), "--height", "1e9", "--connect-timeout", "1"
    )
    assert error_line(out).endswith(
        "height: must be <= 3 m (an indoor arena's ceiling), got 1000000000.0"
    )


@pytest.mark.parametrize("kind", ["duration", "cache"])
def test_fly_refuses_an_endless_flight_and_a_cache_through_a_file(tmp_path, kind):
    """Both found before any link opens (``--connect-timeout 1`` to drones nobody serves)."""
    swarm = ROOT / "sims" / "crazyflies" / "virtual4.yaml"
    (tmp_path / "afile").write_text("")
    extra = {"duration": ["--duration", "inf"], "cache": ["--cache", str(tmp_path / "afile/c")]}
    out = cli("fly", "swap4", "--crazyflies", str(swarm), "--connect-timeout", "1", *extra[kind])
    expected = {
        "duration": "duration: must be a finite number > 0 (s), got inf",
        "cache": f"cache: {tmp_path / 'afile'} is a file, not a directory",
    }
    assert error_line(out).endswith(expected[kind])


# -- speed floor and speed bound --------------------------------------------------------
@pytest.mark.parametrize("value", [0, 0.0, 1e-12, -0.1])
def test_a_speed_floor_below_min_speed_floor_is_refused(value):
    with pytest.raises(ConfigError, match=r"^speed_floor: must be >= 1e-09 m/s"):
        MPCConfig(speed_floor=value)
    assert MPCConfig(speed_floor=MIN_SPEED_FLOOR).speed_floor == MIN_SPEED_FLOOR


@pytest.mark.parametrize("value", [MAX_SPEED * 1.001, 1e308])
def test_a_speed_bound_above_max_speed_is_refused(value):
    with pytest.raises(ConfigError, match=r"^v_max: must be <= 100 m/s"):
        MPCConfig(v_max=value)
    assert MPCConfig(v_max=MAX_SPEED).v_max == MAX_SPEED


@pytest.mark.parametrize(
    ("setting", "field"), [("speed_floor=0", "speed_floor"), ("v_max=1e308", "v_max")]
)
def test_run_with_a_speed_setting_that_breaks_every_step_is_one_line_exit_2(setting, field):
    assert f"--set {field}: must be" in error_line(cli("run", "swap2", "--set", setting))

"""Robots stepped in worker processes (``simulate(workers=W)``, ``sims.parallel``): the same
run bit for bit, bad ``workers`` refused, a worker's failure an error and never a hang."""

import multiprocessing
import os
import pickle
import signal
from dataclasses import fields, is_dataclass, replace

import numpy as np
import pytest

from sims.cli import main
from sims.noise import ProcessNoise
from sims.parallel import WorkerError
from sims.run_log import RunLog
from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation import ConfigError, SQPController
from sqp_formation.bvc import BVCController

MEASURED = {"step_time", "solver_time"}  # wall-clock times: the only fields that may differ


def _same(a, b, where: str) -> None:
    """``a`` and ``b`` equal bit for bit: arrays by dtype, shape and bytes."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and (a.dtype, a.shape) == (b.dtype, b.shape), where
        if a.dtype == object:
            assert np.array_equal(a, b), where
        else:
            assert np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"), where
            assert a.tobytes() == b.tobytes(), where  # also -0.0 against 0.0
    elif is_dataclass(a):
        assert type(a) is type(b), where
        for f in fields(a):
            _same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, tuple | list):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{i}]")
    else:
        assert type(a) is type(b) and a == b, where


def assert_same_log(serial: RunLog, parallel: RunLog) -> None:
    for f in fields(RunLog):
        a, b = getattr(serial, f.name), getattr(parallel, f.name)
        if f.name in MEASURED:
            assert a.shape == b.shape, f.name  # the same robot-steps ran
        else:
            _same(a, b, f.name)


def _short(name: str, duration: float | None = None, **family):
    scenario = load_scenario(name, **family)
    return scenario if duration is None else replace(scenario, duration=duration)


@pytest.mark.parametrize(
    ("scenario", "workers", "options"),
    [
        (_short("swap4"), 2, {}),  # to the end: reached_step
        (_short("pentagon", 10.0), 2, {}),  # a formation
        (_short("circle", 6.0, robots=8), 2, {"noise": (1, 3)}),  # drawn in the simulator
        (_short("circle", 5.0, robots=8), 2, {"controller_factory": BVCController}),
        (_short("reconfigure", 9.0), 2, {}),  # a reshape event at 8 s
        (_short("dropout", 7.0), 3, {}),  # robot 2 leaves at 6 s; groups of 2, 2, 1
    ],
    ids=["swap4", "pentagon", "circle8-noise", "circle8-bvc", "reconfigure", "dropout-3"],
)
def test_workers_give_the_serial_run_bit_for_bit(scenario, workers, options):
    def run(workers):
        noise = ProcessNoise(*options["noise"]) if "noise" in options else None  # stateful
        factory = options.get("controller_factory")
        return simulate(scenario, controller_factory=factory, noise=noise, workers=workers)

    serial, parallel = run(1), run(workers)
    assert_same_log(serial, parallel)
    assert serial.states.shape[0] > 20 and np.isfinite(serial.step_time).all()
    if scenario.events:
        assert len(parallel.formation) == 1 + len(scenario.events)
    assert not _our_workers()


def test_swap4_reaches_with_workers():
    log = simulate(load_scenario("swap4"), workers=2)
    assert log.reached_step is not None


def test_step_results_pickle():
    config = load_scenario("obstacle").controller
    ctl = SQPController(config, (4.0, 0.0, 0.0))
    res = ctl.step(np.zeros(3), [], [], 0)
    _same(pickle.loads(pickle.dumps(res)), res, "StepResult")


@pytest.mark.parametrize("workers", [0, -2, 1.5, True, "2", None])
def test_bad_workers_are_refused(workers):
    with pytest.raises(ConfigError, match=r"^workers: "):
        simulate(_short("swap2", 0.4), workers=workers)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--workers", "0"], "sqp-formation: error: workers: must be >= 1, got 0"),
        (["--workers", "-1"], "sqp-formation: error: workers: must be >= 1, got -1"),
        (["--workers", "2", "--async"], "sqp-formation: error: workers: not with --async"),
    ],
)
def test_cli_refuses_bad_workers(args, message, capsys):
    assert main(["run", "swap2", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and len(err.strip().splitlines()) == 1


def test_cli_refuses_a_workers_that_is_not_an_integer(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["run", "swap2", "--workers", "two"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--workers" in err and "'two'" in err


def test_cli_run_with_workers(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["run", "swap2", "--workers", "2", "--json", str(out)]) == 0
    assert "swap2: reached=True" in capsys.readouterr().out and out.exists()


def test_a_factory_that_does_not_pickle_is_refused():
    class Local(SQPController):
        pass

    for factory in (Local, lambda config, goal, i: SQPController(config, goal, i)):
        with pytest.raises(ValueError, match=r"^controller_factory: .* must pickle"):
            simulate(_short("swap2", 0.4), controller_factory=factory, workers=2)
    assert not _our_workers()


class FailingStep(SQPController):
    """Robot 3 raises at step 2 (in worker 1 of 2 on swap4)."""

    def step(self, state, obstacles, messages, k=None):
        if self.robot_id == 3 and k == 2:
            raise RuntimeError("robot 3 broke at step 2")
        return super().step(state, obstacles, messages, k)


class FailingSetup(SQPController):
    """Robot 1 refuses its configuration."""

    def __init__(self, config, goal, robot_id=0):
        if robot_id == 1:
            raise ConfigError("formation", "robot 1 refuses")
        super().__init__(config, goal, robot_id)


class Unpicklable(RuntimeError):
    """An exception that cannot be sent back as it is."""

    def __init__(self, a, b):
        super().__init__(f"{a} and {b}")


class FailingUnpicklably(SQPController):
    def step(self, state, obstacles, messages, k=None):
        raise Unpicklable("this", "that")


class Dying(SQPController):
    """Robot 0's process ends without a word at step 1."""

    def step(self, state, obstacles, messages, k=None):
        if self.robot_id == 0 and k == 1:
            os._exit(3)
        return super().step(state, obstacles, messages, k)


def test_an_exception_in_a_worker_is_raised_in_the_simulator():
    with pytest.raises(RuntimeError, match="robot 3 broke at step 2") as info:
        simulate(load_scenario("swap4"), controller_factory=FailingStep, workers=2)
    notes = "\n".join(getattr(info.value, "__notes__", []))
    assert "simulator worker 1 (robots 2..3) while step 2" in notes and "Traceback" in notes
    assert not _our_workers()


def test_a_config_error_in_a_worker_is_the_same_config_error():
    with pytest.raises(ConfigError) as info:
        simulate(load_scenario("swap4"), controller_factory=FailingSetup, workers=2)
    assert str(info.value) == "formation: robot 1 refuses"  # the CLI's one line
    assert (info.value.field, info.value.problem) == ("formation", "robot 1 refuses")
    assert "while building its controllers" in "\n".join(info.value.__notes__)
    assert not _our_workers()


def test_an_exception_that_does_not_pickle_becomes_a_worker_error():
    with pytest.raises(WorkerError, match=r"^Unpicklable: this and that \(raised in simulator"):
        simulate(load_scenario("swap2"), controller_factory=FailingUnpicklably, workers=2)
    assert not _our_workers()


def test_a_worker_that_dies_is_an_error_not_a_hang():
    with pytest.raises(WorkerError, match=r"worker 0 \(robots 0\.\.1\) .*code 3 .*step 1"):
        simulate(load_scenario("swap4"), controller_factory=Dying, workers=2)
    assert not _our_workers()


def _our_workers() -> list:
    """The simulator's worker processes still alive."""
    return [p for p in multiprocessing.active_children() if p.name.startswith("sqp-formation")]


def test_a_ctrl_c_while_the_workers_start_does_not_kill_them(monkeypatch):
    """A terminal's Ctrl-C reaches the workers too, also while their interpreter still
    imports (before they can ignore it): it is held until they do, so they live and run
    (before, each died with a KeyboardInterrupt traceback from inside an import)."""
    start = multiprocessing.context.SpawnProcess.start

    def start_then_ctrl_c(self):
        start(self)
        os.kill(self.pid, signal.SIGINT)

    monkeypatch.setattr(multiprocessing.context.SpawnProcess, "start", start_then_ctrl_c)
    log = simulate(load_scenario("swap2"), workers=2)
    assert log.reached_step is not None
    assert not _our_workers()

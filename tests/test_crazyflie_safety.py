"""The safety behaviours of ``sqp-formation fly`` against virtual Crazyflies (issue 17):
Ctrl-C lands every drone, ``--estop`` (or a second Ctrl-C) stops them, an exception in the
loop lands them, and the pre-flight checks refuse a misplaced drone or a low battery before
anything takes off. Latencies are measured on the virtual side (both processes stamp with
the system-wide ``time.monotonic()``) and printed, not asserted."""

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cflib")

from sims.virtual_crazyflie import DroneFaults, VirtualDroneSpec, VirtualSwarm
from sqp_formation.crazyflie.cflib_adapter import CrazyflieSwarm
from sqp_formation.crazyflie.flight import Flight, FlightConfig, RecordingController
from tests import processes
from tests.test_crazyflie_fly import swarm_file
from tests.test_crazyflie_virtual import entries_for, free_udp_ports, wait_for

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parents[1]


def start_fly(tmp_path, path, *extra):
    """``fly narrow_passage`` as the console script runs it (``python -m sims.console``:
    no thread but the main one takes the Ctrl-C these tests send)."""
    argv = [sys.executable, "-m", "sims.console", "fly", "narrow_passage"]
    argv += ["--crazyflies", str(path)]
    argv += ["--cache", str(tmp_path / "cache"), *extra]
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    return processes.started(argv, cwd=ROOT, **pipes)


def interrupt_mid_flight(tmp_path, *extra, signals=1):
    """Fly narrow_passage with two virtual drones, SIGINT the process 1 s into the mission
    (``signals`` times, 0.3 s apart); returns the signal times, the virtual swarm, the exit
    status and the time from the first signal to the exit (s)."""
    ports = free_udp_ports(2)
    path = swarm_file(tmp_path, "narrow_passage", ports)
    vs = VirtualSwarm([VirtualDroneSpec(p) for p in ports]).start()
    try:
        with start_fly(tmp_path, path, *extra) as proc:
            flying = wait_for(
                lambda: all(d.first_velocity is not None for d in vs.drones), timeout=40.0
            )
            assert flying, proc.stderr.read() if proc.poll() is not None else "no setpoint"
            time.sleep(1.0)
            sent = []
            for _ in range(signals):
                sent.append(time.monotonic())
                proc.send_signal(signal.SIGINT)
                time.sleep(0.3)
            try:
                code = proc.wait(timeout=15)
            except subprocess.TimeoutExpired:  # say where it hangs: fly dumps its threads on USR1
                proc.send_signal(signal.SIGUSR1)
                time.sleep(1.0)
                proc.kill()
                stderr = proc.communicate()[1][-6000:]
                pytest.fail(f"fly did not exit 15 s after SIGINT:\n{stderr}")
            exited = time.monotonic() - sent[0]
            wait_for(lambda: all(d.mode in ("landed", "locked") for d in vs.drones), timeout=10.0)
            return sent, vs, code, exited, proc.stdout.read() + proc.stderr.read()
    finally:
        vs.close()


def test_ctrl_c_lands_every_drone(tmp_path):
    sent, vs, code, exited, stdout = interrupt_mid_flight(tmp_path)
    latencies = [d.first_event("land", after=sent[0]) - sent[0] for d in vs.drones]
    print(f"land after SIGINT: {[f'{1e3 * v:.1f} ms' for v in latencies]}, exit {exited:.2f} s")
    assert code == 130, stdout
    for d in vs.drones:
        assert d.first_event("notify_stop", after=sent[0]) is not None
        assert d.mode == "landed" and not d.crashed
    assert "SIGINT" in stdout


def test_ctrl_c_with_estop_stops_every_drone(tmp_path):
    sent, vs, code, exited, _ = interrupt_mid_flight(tmp_path, "--estop")
    latencies = [d.first_event("hl_stop", after=sent[0]) - sent[0] for d in vs.drones]
    print(f"stop after SIGINT: {[f'{1e3 * v:.1f} ms' for v in latencies]}, exit {exited:.2f} s")
    assert code == 130
    for d in vs.drones:
        assert d.first_event("land", after=sent[0]) is None
        assert d.first_event("motors_off:hl_stop", after=sent[0]) is not None


def test_a_second_ctrl_c_while_landing_stops_the_motors(tmp_path):
    sent, vs, code, _, output = interrupt_mid_flight(tmp_path, signals=2)
    assert code == 130
    for d in vs.drones:
        land = d.first_event("land", after=sent[0])
        stop = d.first_event("hl_stop", after=sent[1])
        events = [(round(t - sent[0], 3), k) for t, k in d.events if t > sent[0] - 0.5]
        assert land is not None and stop is not None and land < stop, (events, output)


@pytest.mark.parametrize(
    ("faults", "match"),
    [
        (DroneFaults(estimate_offset=(1.0, 0.0)), r"cf1: position estimate .* is 1\.00 m from"),
        (DroneFaults(battery=3.4), r"cf1: battery 3\.40 V below 3\.70 V"),
    ],
)
def test_preflight_refuses_naming_the_drone_and_nothing_takes_off(tmp_path, faults, match):
    ports = free_udp_ports(2)
    path = swarm_file(tmp_path, "narrow_passage", ports)
    specs = [VirtualDroneSpec(ports[0]), VirtualDroneSpec(ports[1], faults=faults)]
    with VirtualSwarm(specs) as vs:
        with start_fly(tmp_path, path) as proc:
            _, stderr = proc.communicate(timeout=40)
        events = [k for d in vs.drones for _, k in d.events]
    assert proc.returncode == 2
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and re.search(match, lines[0]), stderr
    assert "cf0" not in lines[0]
    assert "takeoff" not in events and "first_velocity" not in events


class ExplodingAgent:
    """An agent whose step raises (a bug in the loop, not a failed controller step)."""

    def __init__(self, robot):
        self.robot = robot
        self.swarm = "test"
        self.config = type("C", (), {"period": 0.2})()
        self.controller = RecordingController(type("Ctl", (), {"u_max": np.ones(3)})())
        self.obstacles = lambda t: []

    def step_once(self, now):
        raise RuntimeError("boom")


class NullTransport:
    def publish(self, key, payload):
        pass


def test_an_exception_in_the_loop_lands_every_drone_before_it_propagates(tmp_path):
    ports = free_udp_ports(2)
    vs = VirtualSwarm([VirtualDroneSpec(p, (2.0 * i, 0.0)) for i, p in enumerate(ports)]).start()
    plant = CrazyflieSwarm(entries_for(ports), cache_dir=tmp_path / "cache")
    network = type("Net", (), {"time": 0.0, "advance": lambda self, t: None})()
    try:
        plant.connect(timeout=5.0)
        plant.start_logging()
        config = FlightConfig(takeoff_duration=0.5, land_duration=0.5)
        agents = [ExplodingAgent(i) for i in range(2)]
        flight = Flight(
            plant, agents, network, NullTransport(), config, lambda s, a: False, 10.0, 0.4
        )
        flight.preflight(np.array([[0.0, 0.0], [2.0, 0.0]]))
        with pytest.raises(RuntimeError, match="boom"):
            flight.fly()
        assert wait_for(lambda: all(d.mode == "landed" for d in vs.drones))
        for d in vs.drones:
            assert d.first_event("land") is not None and not d.crashed
        assert any("exception: RuntimeError: boom" in text for _, text in flight.events)
    finally:
        plant.close(timeout=3.0)
        vs.close()


def fly_narrow_passage(tmp_path, faults):
    """Fly narrow_passage with two virtual drones with ``faults`` (one each); returns the
    exit status, the standard output and the virtual swarm's summary."""
    ports = free_udp_ports(2)
    path = swarm_file(tmp_path, "narrow_passage", ports)
    specs = [VirtualDroneSpec(p, faults=f) for p, f in zip(ports, faults, strict=True)]
    with VirtualSwarm(specs) as vs:
        with start_fly(tmp_path, path) as proc:
            stdout, _ = proc.communicate(timeout=50)
        return proc.returncode, stdout, vs.summary()


def test_a_sagging_battery_lands_every_drone(tmp_path):
    sag = DroneFaults(battery=3.9, sag=0.2)  # 3.3 V after 3 s with the motors on
    code, stdout, drones = fly_narrow_passage(tmp_path, [DroneFaults(), sag])
    assert code == 0
    assert "cf1 battery" in stdout and "below 3.30 V" in stdout
    for d in drones:
        kinds = [k for _, k in d["events"]]
        assert "first_velocity" in kinds and "landed" in kinds and not d["crashed"]


@pytest.mark.timeout(20)
def test_a_signal_while_the_main_thread_holds_the_flight_lock_still_lands(tmp_path):
    """The main thread holds the flight's lock for a moment every step; a SIGINT arriving
    then must not wait for that lock inside the main thread (a deadlock that hung ``fly``
    after Ctrl-C about once in a few full test runs)."""
    ports = free_udp_ports(1)
    plant = CrazyflieSwarm(entries_for(ports), cache_dir=tmp_path / "cache")  # not connected
    network = type("Net", (), {"time": 0.0, "advance": lambda self, t: None})()
    flight = Flight(plant, [], network, NullTransport(), FlightConfig(), lambda s, a: False, 1, 0.4)
    with flight.signals():
        with flight._lock:  # where set_command and the lost-drone bookkeeping hold it
            signal.raise_signal(signal.SIGINT)
            time.sleep(0.2)  # the main thread runs on, still holding the lock
            assert flight._request is None
        assert wait_for(lambda: flight._request == "land", timeout=2.0)
    assert flight.signal_at is not None and "SIGINT" in flight._request_reason


def test_a_late_land_command_still_lands_before_the_links_close(tmp_path):
    """The land command can reach a drone later than the setpoints after it; ``fly`` closes
    the links (cflib's closing setpoint stops the motors) only ``land_settle`` after the
    landing's duration, so a land handled 0.15 s late must not drop a drone from the air."""
    late = DroneFaults(battery=3.9, sag=0.2, hl_latency=0.15)  # lands 3 s into the flight
    code, stdout, drones = fly_narrow_passage(tmp_path, [late, late])
    assert code == 0, stdout
    for d in drones:
        kinds = [k for _, k in d["events"]]
        assert "land" in kinds and "landed" in kinds and not d["crashed"], d["events"]

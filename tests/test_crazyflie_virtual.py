"""The virtual Crazyflie against real cflib over its ``udp://`` driver, the swarm file, the
units, and the ``fly`` command's one-line refusals of bad input (issue 17)."""

import json
import math
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cflib")

from sims.virtual_crazyflie import VirtualDroneSpec, VirtualSwarm
from sqp_formation.crazyflie.cflib_adapter import CrazyflieSwarm
from sqp_formation.crazyflie.errors import ConnectError
from sqp_formation.crazyflie.flight import Flight, FlightConfig
from sqp_formation.crazyflie.swarm_file import (
    CrazyflieEntry,
    load_swarm_file,
    parse_swarm,
)
from sqp_formation.crazyflie.units import yaw_to_theta
from sqp_formation.errors import ConfigError
from tests import processes

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parents[1]


def free_udp_ports(n: int) -> list[int]:
    """n UDP ports on 127.0.0.1 that were free a moment ago."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def entries_for(ports, names=None):
    return [
        CrazyflieEntry(names[i] if names else f"cf{i}", f"udp://127.0.0.1:{p}", i)
        for i, p in enumerate(ports)
    ]


@pytest.fixture
def one_drone(tmp_path):
    """A virtual drone at (1, 2) with yaw 90 deg, and real cflib connected to it."""
    port = free_udp_ports(1)[0]
    swarm = VirtualSwarm([VirtualDroneSpec(port, (1.0, 2.0), 90.0)]).start()
    plant = CrazyflieSwarm(entries_for([port]), cache_dir=tmp_path / "cache")
    try:
        plant.connect(timeout=5.0)
        plant.start_logging()
        yield swarm, plant
    finally:
        plant.close(timeout=3.0)
        swarm.close()


def wait_for(predicate, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_cflib_connects_and_logs_the_state_at_50_hz(one_drone):
    _swarm, plant = one_drone
    assert wait_for(lambda: plant.log_packets(0) >= 30)
    rows = plant.log_since(0, 0.0)
    x, y, z, _yaw, vbat = plant.state(0)[:5]
    assert (x, y, z) == pytest.approx((1.0, 2.0, 0.0))
    assert vbat == pytest.approx(4.1, abs=1e-6)
    # the drone's own time stamps (ms) of consecutive packets: one every 20 ms = 50 Hz
    stamps = [s for s, *_ in swarm_stamps(plant)]
    assert np.median(np.diff(stamps)) <= 20
    assert len(rows) >= 30


def swarm_stamps(plant):
    """(drone time stamp ms,) of the log packets the adapter kept, read from cflib's
    callback arguments: recorded here by re-subscribing for a few packets."""
    got = []
    conf = plant.links[0].logconf
    conf.data_received_cb.add_callback(lambda ts, data, c: got.append((ts,)))
    wait_for(lambda: len(got) >= 20)
    return got


def test_yaw_90_degrees_is_measured_as_half_pi(one_drone):
    _, plant = one_drone
    assert wait_for(lambda: plant.state(0) is not None)
    assert yaw_to_theta(plant.state(0)[3]) == pytest.approx(math.pi / 2, abs=1e-6)


def test_a_yaw_rate_of_0_3_rad_per_s_arrives_as_17_2_degrees_per_s(one_drone):
    swarm, plant = one_drone
    assert wait_for(lambda: plant.state(0) is not None)
    flight = Flight(plant, [], None, None, FlightConfig(), lambda s, a: False, 10.0, 0.4)
    flight.set_command(0, (1.0, 2.0, math.pi / 2), [0.0, 0.0, 0.3])  # v, phi, omega
    flight.send_setpoints(time.monotonic())
    assert wait_for(lambda: swarm.drones[0].last_raw_setpoint is not None)
    kind, vx, vy, _vz, yaw_rate = swarm.drones[0].last_raw_setpoint
    assert kind == 8  # velocity-world (protocol version 12)
    assert yaw_rate == pytest.approx(17.19, abs=0.01)
    assert (vx, vy) == pytest.approx((0.0, 0.0))


def test_high_level_take_off_velocity_setpoints_and_landing(one_drone):
    swarm, plant = one_drone
    plant.takeoff(0, 0.5, 0.5)
    assert wait_for(lambda: plant.state(0) is not None and plant.state(0)[2] > 0.45)
    for _ in range(10):
        plant.send_velocity(0, 0.5, 0.0, 0.0, 0.0)
        time.sleep(0.05)
    plant.land(0, 0.5)  # without notify-setpoint-stop the firmware ignores it
    time.sleep(0.1)
    assert swarm.drones[0].first_event("hl_ignored") is not None
    plant.notify_stop(0)
    plant.land(0, 0.5)
    assert wait_for(lambda: swarm.drones[0].mode == "landed")
    assert swarm.drones[0].position[0] > 1.1  # it flew +x
    assert not swarm.drones[0].crashed


def test_the_watchdog_levels_out_at_500_ms_and_cuts_the_motors_at_2_s(one_drone):
    swarm, plant = one_drone
    plant.takeoff(0, 0.5, 0.3)
    assert wait_for(lambda: plant.state(0) is not None and plant.state(0)[2] > 0.45)
    plant.send_velocity(0, 0.3, 0.0, 0.0, 0.0)
    drone = swarm.drones[0]
    assert wait_for(lambda: drone.first_event("hit_floor") is not None, timeout=5.0)
    last = drone.setpoint_times[-1]
    level = drone.first_event("level") - last
    off = next(t for t, k in drone.events if k == "motors_off:watchdog") - last
    assert 0.5 <= level < 0.6
    assert 2.0 <= off < 2.1
    assert drone.crashed


def test_the_latency_pings_stop_before_the_socket_closes(one_drone):
    """cflib's ping thread sends every 0.1 s; a ping on the just-closed socket made its
    error callback join the ping thread from itself (a thread exception at disconnect)."""
    _, plant = one_drone
    link = plant.links[0].cf.link
    assert wait_for(lambda: any(t.name == "ping_thread" for t in threading.enumerate()))
    alive_at_close = []
    close = link.close

    def recording_close():
        alive_at_close.append(any(t.name == "ping_thread" for t in threading.enumerate()))
        close()

    link.close = recording_close
    plant.close(timeout=3.0)
    assert alive_at_close == [False]


def test_connect_times_out_on_a_peer_that_never_answers(tmp_path):
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    try:
        plant = CrazyflieSwarm(
            [CrazyflieEntry("mute", f"udp://127.0.0.1:{silent.getsockname()[1]}", 0)]
        )
        with pytest.raises(ConnectError, match=r"mute .* no answer within 0.5 s"):
            plant.connect(timeout=0.5)
    finally:
        silent.close()


# -- the swarm file --------------------------------------------------------------------
def test_the_shipped_swarm_files_are_valid():
    four = load_swarm_file(ROOT / "sims/crazyflies/virtual4.yaml", robots=4)
    five = load_swarm_file(ROOT / "sims/crazyflies/virtual5.yaml", robots=5)
    assert [e.uri for e in four] == [f"udp://127.0.0.1:{19850 + i}" for i in range(4)]
    assert len(five) == 5 and five[0].initial_position is not None


@pytest.mark.parametrize(
    ("robots", "match"),
    [
        ({"a": {"robot": 0}}, r"robots\.a\.uri: missing"),
        (
            {
                "a": {"uri": "udp://127.0.0.1:1", "robot": 0},
                "b": {"uri": "udp://127.0.0.1:1", "robot": 1},
            },
            r"robots\.b\.uri: udp://127.0.0.1:1 is also a's",
        ),
        ({"a": {"uri": "udp://127.0.0.1:1", "robot": 7}}, r"robots\.a\.robot: index 7 is not in"),
        ({"a": {"uri": "udp://127.0.0.1:1"}}, r"robots\.a\.robot: missing"),
        ({"a": {"uri": "http://x", "robot": 0}}, r"robots\.a\.uri: expected one of"),
        ({"a": {"uri": "udp://127.0.0.1:1", "robot": 0, "colour": 1}}, r"robots\.a\.colour"),
        (
            {"a": {"uri": "udp://127.0.0.1:1", "robot": 0, "initial_position": [1]}},
            r"initial_position: expected",
        ),
    ],
)
def test_bad_swarm_files_name_the_field(robots, match):
    with pytest.raises(ConfigError, match=match):
        parse_swarm({"robots": robots}, robots=4)


def run_cli(*argv, timeout=60):
    return processes.run([sys.executable, "-m", "sims.cli", *argv], timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("robots:\n  cf0:\n    robot: 0\n", "cf0.uri: missing"),
        (
            "robots:\n  cf0: {uri: 'udp://127.0.0.1:9', robot: 0}\n"
            "  cf1: {uri: 'udp://127.0.0.1:9', robot: 1}\n",
            "cf1.uri: udp://127.0.0.1:9 is also cf0's",
        ),
        (
            "robots:\n  cf0: {uri: 'udp://127.0.0.1:9', robot: 5}\n",
            "index 5 is not in the scenario",
        ),
        (
            "robots:\n  cf0: {uri: 'udp://127.0.0.1:9', robot: 0}\n",
            r"no drone flies scenario robot",
        ),
    ],
)
def test_fly_refuses_a_bad_swarm_file_in_one_line(tmp_path, body, match):
    path = tmp_path / "bad.yaml"
    path.write_text(body)
    out = run_cli("fly", "narrow_passage", "--crazyflies", str(path))
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1
    assert "bad.yaml" in out.stderr
    assert re.search(match, out.stderr), out.stderr


def test_fly_refuses_an_unreachable_port_in_one_line(tmp_path):
    a, b = free_udp_ports(2)
    path = tmp_path / "two.yaml"
    path.write_text(
        f"robots:\n  cfA: {{uri: 'udp://127.0.0.1:{a}', robot: 0}}\n"
        f"  cfB: {{uri: 'udp://127.0.0.1:{b}', robot: 1}}\n"
    )
    out = run_cli(
        "fly",
        "narrow_passage",
        "--crazyflies",
        str(path),
        "--connect-timeout",
        "2",
        "--cache",
        str(tmp_path / "cache"),
    )
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "could not connect cfA" in lines[0] and "cfB" in lines[0]


def test_virtual_crazyflie_command_serves_answers_and_reports_on_sigint(tmp_path):
    base = free_udp_ports(1)[0]
    report = tmp_path / "virtual.json"
    argv = [sys.executable, "-m", "sims.cli", "virtual-crazyflie", "--count", "2"]
    argv += ["--port", str(base), "--json", str(report), "--battery", "1@3.5"]
    with processes.started(argv, cwd=ROOT, stdout=subprocess.PIPE, text=True) as proc:
        assert "serving 2 virtual Crazyflies" in proc.stdout.readline()
        plant = CrazyflieSwarm(entries_for([base, base + 1]), cache_dir=tmp_path / "cache")
        try:
            plant.connect(timeout=5.0)
            plant.start_logging()
            assert wait_for(lambda: plant.state(1) is not None)
            assert plant.state(1)[4] == pytest.approx(3.5, abs=1e-6)
        finally:
            plant.close(timeout=3.0)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    drones = json.loads(report.read_text())["drones"]
    assert [d["port"] for d in drones] == [base, base + 1]
    assert drones[1]["battery_v"] == pytest.approx(3.5)


def test_virtual_crazyflie_refuses_a_port_in_use_in_one_line():
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    try:
        out = run_cli("virtual-crazyflie", "--count", "1", "--port", str(taken.getsockname()[1]))
    finally:
        taken.close()
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1 and "port: cannot bind" in out.stderr

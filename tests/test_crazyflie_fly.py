"""``sqp-formation fly`` end to end: real cflib in a child process flies swap4 against four
virtual Crazyflies served here, over cflib's ``udp://`` driver (issue 17)."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cflib")

from sims.scenario import load_scenario
from sims.virtual_crazyflie import DroneFaults, VirtualDroneSpec, VirtualSwarm
from tests import processes
from tests.test_cli_interrupts import threads_taking_sigint
from tests.test_crazyflie_virtual import free_udp_ports

pytestmark = pytest.mark.timeout(90)
ROOT = Path(__file__).resolve().parents[1]


def swarm_file(tmp_path, scenario: str, ports) -> Path:
    """A swarm file flying ``scenario``'s robots with virtual drones on ``ports``, each
    drone's estimator reset to its robot's start."""
    lines = ["robots:"]
    for i, (r, port) in enumerate(zip(load_scenario(scenario).robots, ports, strict=False)):
        lines += [
            f"  cf{i}:",
            f"    uri: udp://127.0.0.1:{port}",
            f"    robot: {i}",
            f"    initial_position: [{r.start[0]}, {r.start[1]}, 0.0]",
            f"    initial_yaw_deg: {np.degrees(r.start[2])}",
        ]
    path = tmp_path / f"{scenario}.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


def fly(tmp_path, scenario, path, *extra, timeout=80):
    """``fly`` as the console script runs it (``python -m sims.console``): its result, its
    metrics (None when none were written) and the threads of it, sampled from /proc every
    0.1 s, that do not block SIGINT but its main one."""
    out = tmp_path / "fly.json"
    argv = [sys.executable, "-m", "sims.console", "fly", scenario, "--crazyflies", str(path)]
    argv += ["--json", str(out), "--cache", str(tmp_path / "cache"), *extra]
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    taking: set[str] = set()
    with processes.started(argv, cwd=ROOT, **pipes) as proc:
        end = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < end:
            taking.update(threads_taking_sigint(proc.pid))
            time.sleep(0.1)
        stdout, stderr = proc.communicate(timeout=max(end - time.monotonic(), 1.0))
    done = subprocess.CompletedProcess(argv, proc.returncode, stdout, stderr)
    return done, (json.loads(out.read_text()) if out.exists() else None), sorted(taking)


def test_swap4_flies_end_to_end_against_four_virtual_crazyflies(tmp_path):
    ports = free_udp_ports(4)
    path = swarm_file(tmp_path, "swap4", ports)
    with VirtualSwarm([VirtualDroneSpec(p, (0.5 * i, 0.0)) for i, p in enumerate(ports)]) as vs:
        done, metrics, taking = fly(tmp_path, "swap4", path, "--plot", str(tmp_path / "tracks.png"))
        virtual = vs.summary()
        distances = vs.min_distances()
    assert done.returncode == 0, done.stderr
    print(done.stdout)
    assert metrics["reached"] is True
    assert metrics["collisions"] == 0 and metrics["safety_intrusions"] == 0
    flight = metrics["flight"]
    assert flight["outcome"] == "goal reached"
    assert flight["log_rate_safety_intrusion"] is False
    for d in flight["drones"]:  # rates from counts; the largest gaps are printed, not asserted
        assert d["setpoint_rate_hz"] >= 10
        assert d["lost_at_s"] is None  # no state ever older than 0.3 s
    for d in virtual:  # on the drones' side: every one took off, flew, landed softly
        kinds = [k for _, k in d["events"]]
        assert kinds.index("takeoff") < kinds.index("first_velocity") < kinds.index("land")
        assert kinds.index("notify_stop") < kinds.index("land")
        assert "landed" in kinds and not d["crashed"] and d["mode"] == "landed"
        assert d["setpoints"]["rate_hz"] >= 10
        assert "level" not in kinds  # the 500 ms watchdog never fired
    assert distances[np.isfinite(distances)].min() >= 2 * 0.4 - 0.01  # 2 r_safety - 1 cm, truth
    goals = np.array([r.goal[:2] for r in load_scenario("swap4").robots])
    final = np.array([d["position_m"][:2] for d in virtual])
    assert np.linalg.norm(final - goals, axis=1).max() < 0.2
    assert (tmp_path / "tracks.png").stat().st_size > 0
    # cflib's threads and the flight's block SIGINT: a Ctrl-C goes to the main thread,
    # never to OSQP's handler while an agent solves there
    assert taking == []


def test_a_dropped_link_is_left_to_the_firmware_and_the_others_keep_clear_and_land(tmp_path):
    ports = free_udp_ports(4)
    path = swarm_file(tmp_path, "swap4", ports)
    specs = [
        VirtualDroneSpec(
            p, (0.5 * i, 0.0), faults=DroneFaults(drop_link_at=5.0 if i == 2 else None)
        )
        for i, p in enumerate(ports)
    ]
    with VirtualSwarm(specs) as vs:
        done, metrics, _ = fly(tmp_path, "swap4", path)
        virtual = vs.summary()
        dropped = vs.drones[2].first_event("link_dropped")
        after = vs.min_distances(after=dropped)
    assert done.returncode == 0, done.stderr
    print(done.stdout)
    lost = metrics["flight"]["drones"][2]
    assert lost["lost_at_s"] is not None and "old" in lost["lost_reason"]
    assert "cf2 lost" in done.stdout
    # the virtual drone: no setpoint after the drop, motors off 2 s after the last one
    assert virtual[2]["crashed"] and virtual[2]["link_dropped"]
    assert virtual[2]["motors_off_after_last_setpoint_s"] == pytest.approx(2.0, abs=0.05)
    for i in (0, 1, 3):
        kinds = [k for _, k in virtual[i]["events"]]
        assert "landed" in kinds and not virtual[i]["crashed"]
        assert after[i, 2] >= 2 * 0.4 - 0.01  # kept 2 r_safety - 1 cm from the lost drone

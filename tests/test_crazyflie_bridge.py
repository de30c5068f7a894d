"""``sqp-formation fly --bridge``: the virtual Crazyflies as the plant of ``sqp-formation
agent`` processes over Zenoh on 127.0.0.1 (issue 17, agents on several machines)."""

import json
import socket
import subprocess
import sys
from contextlib import ExitStack
from pathlib import Path

import pytest

pytest.importorskip("cflib")
pytest.importorskip("zenoh")

from sims.virtual_crazyflie import VirtualDroneSpec, VirtualSwarm
from tests import processes
from tests.test_crazyflie_fly import swarm_file
from tests.test_crazyflie_virtual import free_udp_ports

pytestmark = pytest.mark.timeout(90)
ROOT = Path(__file__).resolve().parents[1]


def free_tcp_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def test_swap2_flown_by_two_agent_processes_through_the_bridge(tmp_path):
    ports = free_udp_ports(2)
    hub, *listen = free_tcp_ports(3)
    path = swarm_file(tmp_path, "swap2", ports)
    out = tmp_path / "bridge.json"
    cli = [sys.executable, "-m", "sims.cli"]
    fly = [*cli, "fly", "swap2", "--crazyflies", str(path), "--bridge", "--swarm", "cft"]
    fly += ["--listen", f"tcp/127.0.0.1:{hub}", "--cache", str(tmp_path / "cache")]
    fly += ["--json", str(out), "--start-timeout", "40"]
    procs = []
    with VirtualSwarm([VirtualDroneSpec(p) for p in ports]) as vs, ExitStack() as stack:
        plant = stack.enter_context(
            processes.started(fly, cwd=ROOT, stdout=subprocess.PIPE, text=True)
        )
        procs.append(plant)
        assert "pre-flight passed" in plant.stdout.readline()  # its Zenoh hub is up
        for i in range(2):
            agent = [*cli, "agent", "--id", str(i), "swap2", "--swarm", "cft"]
            agent += ["--connect", f"tcp/127.0.0.1:{hub}"]
            agent += ["--listen", f"tcp/127.0.0.1:{listen[i]}"]
            started = processes.started(agent, cwd=ROOT, stdout=subprocess.DEVNULL)
            procs.append(stack.enter_context(started))
        stdout = plant.communicate(timeout=80)[0]
        for p in procs[1:]:
            p.wait(timeout=20)
        virtual = vs.summary()
    print(stdout)
    assert plant.returncode == 0
    metrics = json.loads(out.read_text())
    assert metrics["reached"] is True and metrics["collisions"] == 0
    assert metrics["flight"]["outcome"] == "goal reached"
    assert all(p.returncode == 0 for p in procs[1:])  # the agents ended on the stop message
    for d in virtual:
        kinds = [k for _, k in d["events"]]
        assert "first_velocity" in kinds and "landed" in kinds and not d["crashed"]

"""The runtime over real Zenoh on 127.0.0.1: real processes, wall clock, no mocks.

Every process a test starts is reaped in ``finally``; the tests check by pid that none is
left behind.
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from sqp_formation.runtime.wire import topic  # noqa: E402
from sqp_formation.runtime.zenoh_transport import ZenohTransport, control_key  # noqa: E402
from tests import processes  # noqa: E402
from tests.test_cli_interrupts import threads_taking_sigint  # noqa: E402

EXE = shutil.which("sqp-formation") or str(Path(sys.executable).with_name("sqp-formation"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _run(args, timeout=240):
    done = processes.run([EXE, *args], timeout=timeout)
    return done.returncode, done.stdout, done.stderr


def test_two_transports_exchange_latest_only_and_close():
    port = _free_port()
    hub = ZenohTransport("a", listen=[f"tcp/127.0.0.1:{port}"])
    other = None
    try:
        other = ZenohTransport("b", connect=[f"tcp/127.0.0.1:{port}"])
        key = topic("t", "plan", 1)
        hub.subscribe(key)
        hub.declare_alive("sqp/t/alive/a")
        assert other.wait_alive({"sqp/t/alive/a"}, timeout=10)
        assert other.wait_peers(1, timeout=10)
        deadline = time.monotonic() + 10
        got = None
        i = 0
        while got is None or got[0] != bytes([9]):  # the first ones may precede the match
            i = min(i + 1, 9)
            other.publish(key, bytes([i]))
            time.sleep(0.02)
            got = hub.latest(key)
            assert time.monotonic() < deadline, "no message over Zenoh within 10 s"
        assert got[1] <= hub.now()
        hub.close()  # its liveliness token goes with the session
        hub.close()  # idempotent
        end = time.monotonic() + 10
        while "sqp/t/alive/a" in other.alive() and time.monotonic() < end:
            time.sleep(0.02)
        assert "sqp/t/alive/a" not in other.alive()
    finally:
        if other is not None:
            other.close()
        hub.close()


def test_launch_swap2_over_zenoh_reaches_and_leaves_no_process(tmp_path):
    path, trace = tmp_path / "m.json", tmp_path / "t.trace"  # written as named, any suffix
    code, out, err = _run(["launch", "swap2", "--json", str(path), "--trace", str(trace)])
    assert code == 0, err
    m = json.loads(path.read_text())
    assert m["reached"] and m["collisions"] == 0
    # handed to the world, which writes the true trajectory (numpy's .npz format)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.json", "t.trace"]
    with np.load(trace) as recorded:
        assert {"times", "states", "commands", "goals"} <= set(recorded.files)
    assert m["processes"] == 3 and len(m["pids"]) == 3
    assert all(_gone(pid) for pid in m["pids"])
    for key in (
        "deadline_misses",
        "message_age_ms",
        "messages_sent",
        "messages_delivered",
        "realised_loss",
        "agent_step_time_ms",
        "wall_time_s",
    ):
        assert key in m
    assert m["messages_delivered"] > 0 and m["realised_loss"] == 0.0
    assert m["message_age_ms"]["max"] < 1000.0
    assert "deadline misses" in out


def test_no_thread_of_a_launch_but_the_main_ones_takes_a_ctrl_c(tmp_path):
    """Sampled from /proc every 0.1 s while ``launch swap2`` runs: every thread of the
    launcher, the world and the agents but each process's main thread blocks SIGINT, so
    that no Ctrl-C meets OSQP's handler while an agent solves in its main thread. Before,
    the agents' and the world's Zenoh threads (and one thread per subscriber), the agents'
    deadline timers and stop watcher, and the children's OpenBLAS threads (``python -m
    sims.cli`` does not import the CLI with SIGINT blocked) took it."""
    path = tmp_path / "m.json"
    argv = [EXE, "launch", "swap2", "--json", str(path)]
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    taking: set[str] = set()
    most = 0  # processes seen at once
    with processes.started(argv, **pipes) as p:
        end = time.monotonic() + 240
        while p.poll() is None and time.monotonic() < end:
            pids = [p.pid, *processes.descendants_of(p.pid)]
            most = max(most, len(pids))
            for pid in pids:
                taking.update(threads_taking_sigint(pid))
            time.sleep(0.1)
        _, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    assert json.loads(path.read_text())["reached"]
    assert most == 4  # the launcher, the world and two agents
    assert sorted(taking) == []


def test_launch_with_loss_over_zenoh_counts_the_drops(tmp_path):
    path = tmp_path / "m.json"
    code, _, err = _run(["launch", "swap2", "--loss", "0.3", "--delay", "50", "--json", str(path)])
    assert code == 0, err
    m = json.loads(path.read_text())
    assert m["collisions"] == 0
    assert 0.1 < m["realised_loss"] < 0.5
    assert m["message_age_ms"]["median"] >= 50.0


def test_injected_controller_exceptions_over_zenoh_are_failed_steps_not_crashes(tmp_path):
    path = tmp_path / "m.json"
    code, _, err = _run(["launch", "swap2", "--fail-every", "4", "--json", str(path)])
    assert code == 0, err  # no agent crashed (a crash stops the launch with status 1)
    m = json.loads(path.read_text())
    assert m["failed_steps"] >= m["messages_sent"] // 4 - 2 > 0
    assert m["reached"] and m["collisions"] == 0


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--loss", "1.5"], "loss"),
        (["--delay", "-1"], "delay"),
        (["--kill", "9@1"], "kill"),
        (["--kill", "1@x"], "kill"),
        (["--restart", "1@3"], "restart"),
        (["--kill", "1@2", "--kill", "1@3"], "kill"),
        (["--kill", "1@2", "--restart", "1@3", "--restart", "1@4"], "restart"),
        (["--fail-every", "-1"], "fail-every"),
        (["--noise", "9"], "noise"),
    ],
)
def test_launch_bad_input_is_one_line_exit_2(extra, field):
    code, _, err = _run(["launch", "swap4", *extra], timeout=60)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"sqp-formation: error: {field}"), err


def test_agent_with_an_unreachable_connect_is_one_line_exit_2():
    port = _free_port()  # nobody listens there
    code, _, err = _run(["agent", "--id", "0", "swap4", "--connect", f"tcp/127.0.0.1:{port}"], 60)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "connect" in lines[0], err


@pytest.mark.parametrize(
    "sig", [signal.SIGINT, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)]
)
def test_a_signal_stops_every_process_of_a_launch(sig):
    """Ctrl-C (or SIGTERM) during a run: every process exits, none is left, also when the
    launcher was started with SIGINT ignored (as a background job of a non-interactive
    shell starts it; Python then installs no KeyboardInterrupt handler of its own)."""
    # at half the speed swap4 takes 18.6 s once started, so 8 s after the processes exist
    # is mid-run even when starting them takes several seconds (at full speed the run
    # once ended before the signal on a loaded machine: 9.2 s after a slow start)
    ignore_then_exec = (
        "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
        "os.execv(sys.argv[1], sys.argv[1:])"
    )
    argv = [
        sys.executable,
        "-c",
        ignore_then_exec,
        EXE,
        "launch",
        "swap4",
        "--set",
        "mpc.v_max=0.4",
    ]
    children: list[int] = []
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    with processes.started(argv, **pipes) as p:
        # wait until the world and the four agents run (their processes exist), then
        # until the run has started (the launcher prints nothing before the end)
        deadline = time.monotonic() + 120
        while len(children) < 5 and time.monotonic() < deadline:
            children = processes.children_of(p.pid)
            time.sleep(0.2)
        assert len(children) == 5, "the launcher did not start 5 processes"
        time.sleep(8.0)  # mid-run (starting takes a few seconds on a loaded machine)
        p.send_signal(sig)
        out, err = p.communicate(timeout=30)
        assert p.returncode != 0, f"the run ended before the signal:\n{out}\n{err}"
        assert p.returncode == 130 and "sqp-formation: launch interrupted" in err, err
        # checked before leaving the block, whose clean-up would kill what is left
        end = time.monotonic() + 5
        while not all(_gone(c) for c in children) and time.monotonic() < end:
            time.sleep(0.05)
        assert all(_gone(c) for c in children), "a child outlived the launcher"


@pytest.mark.slow
def test_launch_swap4_kill_and_restart_over_zenoh(tmp_path):
    path = tmp_path / "m.json"
    code, _, err = _run(
        ["launch", "swap4", "--kill", "1@4.0", "--restart", "1@8.0", "--json", str(path)], 300
    )
    assert code == 0, err
    m = json.loads(path.read_text())
    assert m["reached"] and m["collisions"] == 0
    assert m["watchdog_stops"] >= 1 and m["agent_runs"] == 4  # the killed one wrote nothing
    assert all(_gone(pid) for pid in m["pids"])


def test_stop_message_ends_a_standalone_agent():
    """An agent run alone waits for its peers; the swarm's stop message ends it then
    (status 0), and so does a SIGTERM."""
    port = _free_port()
    hub = ZenohTransport("hub", listen=[f"tcp/127.0.0.1:{port}"])
    argv = [EXE, "agent", "--id", "0", "swap2", "--connect", f"tcp/127.0.0.1:{port}"]
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    try:
        with processes.started([*argv, "--swarm", "solo"], **pipes) as p:
            assert hub.wait_peers(1, timeout=60)
            # connected is not yet subscribed: published until it is read (or 10 s); before,
            # only a signal ended an agent waiting for its peers
            end = time.monotonic() + 10
            while p.poll() is None and time.monotonic() < end:
                hub.publish(control_key("solo", "stop"), b"stop")
                time.sleep(0.1)
            p.communicate(timeout=10)
            assert p.returncode == 0
        end = time.monotonic() + 10
        while hub.peers() and time.monotonic() < end:  # the first one's session has gone
            time.sleep(0.05)
        with processes.started([*argv, "--swarm", "solo2"], **pipes) as p:
            assert hub.wait_peers(1, timeout=60)
            time.sleep(0.5)  # its handlers are installed before it connects; a margin more
            p.send_signal(signal.SIGTERM)
            p.communicate(timeout=10)
            assert p.returncode == 0
    finally:
        hub.close()

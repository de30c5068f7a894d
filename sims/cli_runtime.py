"""Command-line entry points of the real-time runtime (``docs/runtime.md``).

``launch`` (world plus one process per robot over Zenoh, wall clock), ``agent`` (one robot
alone, e.g. on another machine), ``world`` (the plant alone), ``faults`` (the fault table
from the in-process transport) and ``run --async`` (the asynchronous semantics on a virtual
clock). ``register`` adds them to the ``sqp-formation`` parser of ``sims.cli``.
"""

import argparse
import contextlib
import json
import math
import sys
import time
from pathlib import Path

from sims import json_out
from sims.interrupts import interrupted, worker_pool
from sims.scenario import MAX_SEEDS
from sqp_formation.errors import ConfigError
from sqp_formation.runtime.faults import FaultConfig


def register(subparsers) -> None:
    """Add the runtime's subcommands and ``run``'s ``--async`` options to ``subparsers``."""
    from sims import cli

    names = "swap4, narrow_passage, pentagon, circle, ..."
    launch = subparsers.add_parser(
        "launch", help="world and one process per robot over Zenoh on 127.0.0.1, wall clock"
    )
    cli._scenario_options(launch, names)
    launch.add_argument("--robots", type=int, help="robot count of the circle scenario")
    _fault_options(launch)
    _agent_options(launch)
    launch.add_argument(
        "--kill", action="append", default=[], metavar="ID@T", help="SIGKILL agent ID at T s"
    )
    launch.add_argument(
        "--restart", action="append", default=[], metavar="ID@T", help="restart agent ID at T s"
    )
    launch.add_argument("--noise", type=int, default=0, help="process noise level 0, 1 or 2")
    launch.add_argument("--seed", type=int, default=0, help="seed of noise, faults and phases")
    launch.add_argument("--json", type=Path, help="write the metrics as JSON")
    launch.add_argument("--port", type=int, help="first TCP port (default: free ports)")
    launch.add_argument("--trace", type=Path, help="write the true trajectory (.npz)")
    launch.set_defaults(func=_launch)

    agent = subparsers.add_parser("agent", help="run one robot's agent alone over Zenoh")
    cli._scenario_options(agent, names)
    agent.add_argument("--robots", type=int, help="robot count of the circle scenario")
    agent.add_argument("--id", type=int, required=True, help="robot id")
    _fault_options(agent)
    _agent_options(agent)
    _zenoh_options(agent)
    agent.add_argument("--seed", type=int, default=0, help="seed of faults and phase")
    agent.add_argument("--stats", type=Path, help="write the agent's statistics as JSON")
    agent.add_argument("--incarnation", type=count, default=0, help="restart count (phase seed)")
    agent.add_argument(
        "--start-timeout", type=seconds, default=60.0, help="wait this long for peers (s)"
    )
    agent.set_defaults(func=_agent)

    world = subparsers.add_parser("world", help="run the simulated plant alone over Zenoh")
    cli._scenario_options(world, names)
    world.add_argument("--robots", type=int, help="robot count of the circle scenario")
    _zenoh_options(world)
    world.add_argument("--noise", type=int, default=0, help="process noise level 0, 1 or 2")
    world.add_argument("--seed", type=int, default=0, help="noise seed")
    world.add_argument("--world-rate", dest="world_rate", type=float, default=50.0, help="Hz")
    world.add_argument("--json", type=Path, help="write the metrics as JSON")
    world.add_argument("--hold", type=float, default=0.0, help="run at least this long (s)")
    world.add_argument(
        "--start-timeout", type=seconds, default=60.0, help="wait this long for the agents (s)"
    )
    world.add_argument("--quiet", action="store_true", help="print nothing")
    world.add_argument("--trace", type=Path, help="write the true trajectory (.npz)")
    world.set_defaults(func=_world)

    faults = subparsers.add_parser(
        "faults", help="fault table (loss x delay x seeds) from the in-process transport"
    )
    faults.add_argument("--scenarios", default="swap4,narrow_passage")
    faults.add_argument("--loss", dest="losses", default="0,10,30,50", help="percent list")
    faults.add_argument("--delay", dest="delays", default="0,100,300", help="ms list")
    faults.add_argument("--jitter", type=float, default=0.0, help="ms")
    faults.add_argument("--seeds", type=int, default=10)
    faults.add_argument("--workers", type=int, default=1)
    faults.add_argument("--json", type=Path)
    faults.add_argument("--markdown", type=Path)
    faults.set_defaults(func=_faults)

    run = subparsers.choices["run"]
    run.add_argument(
        "--async",
        dest="async_",
        action="store_true",
        help="asynchronous agents on a virtual clock (in-process transport)",
    )
    _fault_options(run)
    _agent_options(run)
    run.set_defaults(func=_run)


def _fault_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--loss", type=float, help="Bernoulli message loss per link, 0 <= P < 1")
    p.add_argument("--delay", type=float, help="fixed message delay (ms)")
    p.add_argument("--jitter", type=float, help="extra delay, uniform in [0, JITTER] (ms)")


def swarm_name(text: str) -> str:
    """argparse type: a swarm name Zenoh takes literally (one key segment)."""
    from sqp_formation.runtime.wire import check_swarm

    try:
        return check_swarm(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err).removeprefix("swarm: ")) from None


def seconds(text: str) -> float:
    """argparse type: a finite positive duration (s)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a finite time > 0 s, got {text!r}")
    return value


def count(text: str) -> int:
    """argparse type: an integer >= 0 (a seed, a restart count)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _agent_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-message-age", type=float, help="drop plans older than this (s)")
    p.add_argument(
        "--fail-every",
        type=int,
        default=0,
        metavar="N",
        help="fault injection: every N-th controller step raises (0: never)",
    )
    p.add_argument(
        "--async-margin",
        type=float,
        default=None,
        help="added to the agents' safety distance (m), default 0.02",
    )


def _zenoh_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", help="Zenoh listen endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="peer or hub")
    p.add_argument(
        "--swarm", type=swarm_name, default="swarm", help="swarm name in the key expressions"
    )
    p.add_argument(
        "--clock",
        choices=["monotonic", "wall"],
        default="monotonic",
        help="time stamps: monotonic (one machine) or wall (synchronised machines)",
    )


def _run(args) -> int:
    from sims import cli

    if not args.async_:
        if any(getattr(args, k) is not None for k in ("loss", "delay", "jitter")):
            raise ConfigError("async", "--loss, --delay and --jitter need --async")
        agent_only = {
            "--fail-every": args.fail_every != 0,
            "--async-margin": args.async_margin is not None,
            "--max-message-age": args.max_message_age is not None,
        }
        given = [name for name, set_ in agent_only.items() if set_]
        if given:
            verb = "needs" if len(given) == 1 else "need"
            raise ConfigError("async", f"{', '.join(given)} {verb} --async")
        return cli._run(args)
    if args.workers != 1:
        raise ConfigError("workers", "not with --async (its agents run in one process)")
    return run_async(args)


MAX_DELAY_MS = 60_000.0
"""Longest message delay or jitter the faults take (ms): a minute."""
MAX_MARGIN_M = 1.0
"""Largest ``--async-margin`` (m): more than a robot's own size."""


def _faults_from(args, seed: int = 0) -> FaultConfig:
    """The ``--loss``, ``--delay``, ``--jitter`` options (percent as a fraction, ms) checked."""
    loss = 0.0 if args.loss is None else args.loss
    delay = 0.0 if args.delay is None else args.delay
    jitter = 0.0 if args.jitter is None else args.jitter
    if not 0.0 <= loss < 1.0:
        raise ConfigError("loss", f"must be a probability in [0, 1), got {loss:g}")
    if not 0.0 <= delay <= MAX_DELAY_MS:
        raise ConfigError("delay", f"must be in [0, {MAX_DELAY_MS:g}] ms, got {delay:g}")
    if not 0.0 <= jitter <= MAX_DELAY_MS:
        raise ConfigError("jitter", f"must be in [0, {MAX_DELAY_MS:g}] ms, got {jitter:g}")
    return FaultConfig(loss=loss, delay=delay / 1e3, jitter=jitter / 1e3, seed=int(seed))


def _margin(args) -> float:
    from sims.world import ASYNC_MARGIN_M

    margin = ASYNC_MARGIN_M if args.async_margin is None else args.async_margin
    if not 0 <= margin <= MAX_MARGIN_M:
        raise ConfigError("async-margin", f"must be in [0, {MAX_MARGIN_M:g}] m, got {margin:g}")
    return margin


def _fail_every(args) -> int:
    if args.fail_every < 0:
        raise ConfigError("fail-every", f"must be >= 0, got {args.fail_every}")
    return args.fail_every


def _max_age(args) -> float | None:
    age = getattr(args, "max_message_age", None)
    if age is not None and not 0 < age < math.inf:
        raise ConfigError("max-message-age", f"must be a finite time > 0 s, got {age:g}")
    return age


def print_runtime(m: dict) -> None:
    """The runtime's lines after ``run``'s usual ones."""
    from sims import cli

    cli._print_run(m)
    age, st = m["message_age_ms"], m["agent_step_time_ms"]
    loss = m["realised_loss"]
    print(
        f"  runtime: deadline misses {m['deadline_misses']}, failed steps {m['failed_steps']}, "
        f"agent step {st['median']:.2f} ms median ({st['p95']:.2f} p95, {st['p99']:.2f} p99, "
        f"{st['max']:.2f} max), "
        f"message age {age['median']:.0f} ms median ({age['p95']:.0f} p95, {age['max']:.0f} max)"
    )
    print(
        f"  messages sent {m['messages_sent']}, delivered {m['messages_delivered']}, realised "
        f"loss {'n/a' if loss is None else f'{100 * loss:.1f} %'}, robots reached "
        f"{sum(m['robots_reached'])}/{m['robots']}, watchdog stops {m['watchdog_stops']}, "
        f"wall time {m['wall_time_s']:.1f} s"
    )


def run_async(args) -> int:
    """``run SCENARIO --async``: the agents on a virtual clock, in-process transport."""
    from sims import cli
    from sims.noise import ProcessNoise
    from sims.world import run_virtual

    if args.seeds != 1:
        raise ConfigError("seeds", "--async runs one seed; use sqp-formation faults for tables")
    faults = _faults_from(args, args.seed)
    age = _max_age(args)
    scenario = cli._load(args, robots=args.robots)
    factory = cli._controller_factory(args.controller)
    metrics, _, _ = run_virtual(
        scenario,
        faults,
        seed=args.seed,
        noise=ProcessNoise(args.noise, args.seed),
        max_message_age=age,
        factory=factory,
        margin=_margin(args),
        fail_every=_fail_every(args),
    )
    metrics["controller"] = args.controller
    metrics["async_margin_m"] = _margin(args)
    metrics["async"] = {
        "loss": faults.loss,
        "delay_ms": 1e3 * faults.delay,
        "jitter_ms": 1e3 * faults.jitter,
        "seed": args.seed,
    }
    print_runtime(metrics)
    if args.json:
        json_out.write(args.json, metrics)
    return 0


def _scenario_argv(args) -> list[str]:
    """The scenario options of ``args`` as a child process's command line."""
    out = [args.scenario]
    for flag, name in (
        ("--robots", "robots"),
        ("--horizon", "horizon"),
        ("--sharing", "sharing"),
        ("--rate", "rate"),
        ("--stride", "stride"),
        ("--avoidance", "avoidance"),
        ("--alignment", "alignment"),
        ("--solver", "solver"),
    ):
        value = getattr(args, name, None)
        if value is not None:
            out += [flag, str(value)]
    if args.no_avoidance:
        out.append("--no-avoidance")
    for item in args.set:
        out += ["--set", item]
    return out


def _fault_argv(args) -> list[str]:
    out = []
    for flag, name in (("--loss", "loss"), ("--delay", "delay"), ("--jitter", "jitter")):
        if getattr(args, name) is not None:
            out += [flag, repr(getattr(args, name))]
    if args.max_message_age is not None:
        out += ["--max-message-age", repr(args.max_message_age)]
    if args.async_margin is not None:
        out += ["--async-margin", repr(args.async_margin)]
    if args.fail_every:
        out += ["--fail-every", str(args.fail_every)]
    return out


def _stop_on_signals(stop) -> None:
    """SIGTERM and SIGINT set ``stop`` (the loops end within a period, then close)."""
    import signal

    def handler(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def _check_id(scenario, robot: int, field: str) -> int:
    M = len(scenario.robots)
    if not 0 <= robot < M:
        raise ConfigError(field, f"robot {robot} is not in {scenario.name} (ids 0..{M - 1})")
    return robot


def _agent(args) -> int:
    """``sqp-formation agent --id I SCENARIO``: one robot's agent over Zenoh."""
    import threading

    import numpy as np

    from sims import cli
    from sims.world import agent_record, check_runtime_scenario, make_agent
    from sqp_formation import sigint
    from sqp_formation.runtime import zenoh_transport as zt

    scenario = cli._load(args, robots=args.robots)
    check_runtime_scenario(scenario)
    robot = _check_id(scenario, args.id, "id")
    faults = _faults_from(args, args.seed)
    age = _max_age(args)
    dt = scenario.controller.mpc.dt
    M = len(scenario.robots)
    phase = float(np.random.default_rng([args.seed, robot, args.incarnation]).uniform(0, dt))
    stop = threading.Event()
    _stop_on_signals(stop)
    transport = zt.ZenohTransport(
        f"agent/{robot}",
        listen=[args.listen] if args.listen else None,
        connect=args.connect,
        faults=faults,
        clock=_clock(args),
    )
    agent = None
    try:
        start_key, stop_key = (
            zt.control_key(args.swarm, "start"),
            zt.control_key(args.swarm, "stop"),
        )
        transport.subscribe(start_key)
        transport.subscribe(stop_key)

        def watch():  # the stop message ends the agent whenever it comes, even before start
            while not stop.wait(0.02):
                if transport.latest(stop_key) is not None:
                    stop.set()

        sigint.start_deaf(threading.Thread(target=watch, daemon=True))
        agent = make_agent(
            scenario,
            robot,
            transport,
            args.swarm,
            phase,
            0.0,
            age,
            margin=_margin(args),
            fail_every=_fail_every(args),
            restarted=args.incarnation > 0,
        )
        # a direct link to every other agent and to the world before saying I am up
        if not transport.wait_peers(M, args.start_timeout, stop) and not stop.is_set():
            raise ConfigError(
                "connect",
                f"robot {robot}: {transport.peers()} of {M} peers after {args.start_timeout:g} s",
            )
        transport.declare_alive(zt.alive_key(args.swarm, f"agent/{robot}"))
        end = transport.now() + args.start_timeout
        got = None
        while got is None and not stop.is_set() and transport.now() < end:
            got = transport.latest(start_key)
            time.sleep(0.01)
        if got is None:
            if stop.is_set():
                return 0
            raise ConfigError("world", f"no start message after {args.start_timeout:g} s")
        t0 = float(json.loads(got[0])["t0"])
        obstacles = scenario.obstacles
        agent.obstacles = lambda t: _obstacles_at(obstacles, t - t0)
        agent.run(until=t0 + scenario.duration + 5.0, stop=stop)
    finally:
        stop.set()
        try:
            if agent is not None and args.stats is not None:
                record = agent_record(agent)
                record["phase"] = phase
                json_out.write(args.stats, record, indent=None)
        finally:  # Zenoh's threads keep the process alive until the session closes
            transport.close()
    return 0


def _clock(args):
    return time.time if args.clock == "wall" else time.monotonic


def _obstacles_at(obstacles, t: float):
    from sims.simulator import obstacles_at

    return obstacles_at(obstacles, t)


def _world(args) -> int:
    """``sqp-formation world SCENARIO``: the plant over Zenoh."""
    import threading

    from sims import cli
    from sims.noise import ProcessNoise
    from sims.world import check_runtime_scenario, world_process
    from sqp_formation.runtime import zenoh_transport as zt

    scenario = cli._load(args, robots=args.robots)
    check_runtime_scenario(scenario)
    noise = ProcessNoise(args.noise, args.seed)
    stop = threading.Event()
    _stop_on_signals(stop)
    transport = zt.ZenohTransport(
        "world",
        listen=[args.listen] if args.listen else None,
        connect=args.connect,
        clock=_clock(args),
    )
    try:
        metrics = world_process(
            scenario,
            transport,
            args.swarm,
            args.world_rate,
            noise,
            hold_until=args.hold,
            start_timeout=args.start_timeout,
            stop=stop,
            trace=args.trace,
        )
    finally:
        transport.close()
    if metrics is None:
        return 0
    if args.json:
        json_out.write(args.json, metrics)
    if not args.quiet:
        cli._print_run(metrics)
    return 0


def _parse_events(items: list[str], field: str, scenario) -> list[tuple[float, int]]:
    """``ID@T`` items as (T, ID), checked."""
    import math

    out = []
    for item in items:
        robot, sep, at = item.partition("@")
        try:
            robot_id, t = int(robot), float(at)
        except ValueError:
            raise ConfigError(field, f"expected ID@T (robot id @ seconds), got {item!r}") from None
        if not sep or not math.isfinite(t) or t < 0:
            raise ConfigError(field, f"expected ID@T with T >= 0 s, got {item!r}")
        out.append((t, _check_id(scenario, robot_id, field)))
    return sorted(out)


def _check_kill_order(kills, restarts) -> None:
    """Each robot's kills and restarts ((T, ID) each) alternate, a kill first: a restart
    of a robot that is running, or a kill of one already dead (it would do nothing), is a
    ``ConfigError`` naming the option."""
    events = sorted([(t, 0, r) for t, r in kills] + [(t, 1, r) for t, r in restarts])
    dead: set[int] = set()
    for t, restart, robot in events:
        if restart and robot not in dead:
            raise ConfigError("restart", f"robot {robot} is not killed before {t:g} s")
        if not restart and robot in dead:
            raise ConfigError(
                "kill", f"robot {robot} is killed again at {t:g} s without a restart between"
            )
        (dead.discard if restart else dead.add)(robot)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(args) -> int:
    """``sqp-formation launch SCENARIO``: the world and one agent process per robot."""
    import os
    import subprocess
    import tempfile

    from sims import cli
    from sims.noise import ProcessNoise
    from sims.world import aggregate, check_runtime_scenario
    from sqp_formation.runtime import zenoh_transport as zt

    scenario = cli._load(args, robots=args.robots)
    check_runtime_scenario(scenario)
    ProcessNoise(args.noise, args.seed)  # the world checks it too, after the start
    _faults_from(args, args.seed)
    _max_age(args)
    _margin(args)
    _fail_every(args)
    kills = _parse_events(args.kill, "kill", scenario)
    restarts = _parse_events(args.restart, "restart", scenario)
    _check_kill_order(kills, restarts)
    if args.port is not None and not 0 < args.port < 65536:
        raise ConfigError("port", f"must be a TCP port 1..65535, got {args.port}")
    M = len(scenario.robots)
    hub = f"tcp/127.0.0.1:{args.port or _free_port()}"
    swarm = f"launch{os.getpid()}"
    timeout = 60.0 + 3.0 * M
    # the console script's path: its libraries' threads are started with SIGINT blocked
    base = [sys.executable, "-m", "sims.console"]
    common = [*_scenario_argv(args), "--swarm", swarm, "--connect", hub]
    tmp = tempfile.TemporaryDirectory(prefix="sqp-launch-")
    folder = Path(tmp.name)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs: dict[str, subprocess.Popen] = {}
    logs = []
    killed: set[str] = set()
    stats_files: list[Path] = []
    incarnation = dict.fromkeys(range(M), 0)

    def spawn(name: str, argv: list[str]) -> None:
        out = open(folder / f"{name.replace('/', '-')}.log", "w")
        logs.append(out)
        procs[name] = subprocess.Popen(
            argv, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )

    def spawn_agent(robot: int) -> None:
        n = incarnation[robot]
        stats = folder / f"agent-{robot}-{n}.json"
        stats_files.append(stats)
        spawn(
            f"agent/{robot}/{n}",
            [
                *base,
                "agent",
                *common,
                "--id",
                str(robot),
                "--seed",
                str(args.seed),
                "--incarnation",
                str(n),
                "--stats",
                str(stats),
                "--start-timeout",
                str(timeout),
                *_fault_argv(args),
            ],
        )

    import signal

    def interrupt(signum, frame):  # SIGTERM like Ctrl-C: stop, reap, report
        raise KeyboardInterrupt

    # set explicitly for SIGINT too: a launcher started with SIGINT ignored (a background
    # job of a non-interactive shell) would otherwise run on through Ctrl-C, while its
    # agents and world stop on it (``_stop_on_signals``)
    previous = {s: signal.signal(s, interrupt) for s in (signal.SIGTERM, signal.SIGINT)}
    hub_transport = zt.ZenohTransport("launcher", listen=[hub])
    stop_key, start_key = zt.control_key(swarm, "stop"), zt.control_key(swarm, "start")
    world_json = folder / "world.json"
    failure = None
    status = 1  # of a failed launch: 2 when a process refused its input
    wall = time.perf_counter()
    try:
        hub_transport.subscribe(start_key)
        hold = max((t for t, _ in restarts), default=-1.0) + 1.0 if restarts else 0.0
        spawn(
            "world",
            [
                *base,
                "world",
                *common,
                "--noise",
                str(args.noise),
                "--seed",
                str(args.seed),
                "--json",
                str(world_json),
                "--hold",
                str(hold),
                "--quiet",
                "--start-timeout",
                str(timeout),
                *(["--trace", str(args.trace)] if args.trace is not None else []),
            ],
        )
        for robot in range(M):
            spawn_agent(robot)
        end = time.monotonic() + timeout + 10.0
        t0 = None
        while t0 is None:
            got = hub_transport.latest(start_key)
            if got is not None:
                t0 = float(json.loads(got[0])["t0"])
                break
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                failure = f"{dead[0]} exited before the start: {_tail(folder, dead[0])}"
                status = 2 if procs[dead[0]].returncode == 2 else 1
                break
            if time.monotonic() > end:
                failure = f"the processes did not connect within {timeout:g} s"
                break
            time.sleep(0.02)
        schedule = sorted([(t, 0, r) for t, r in kills] + [(t, 1, r) for t, r in restarts])
        while failure is None:
            world = procs["world"]
            if world.poll() is not None:
                if world.returncode != 0:
                    failure = (
                        f"world exited with status {world.returncode}: {_tail(folder, 'world')}"
                    )
                break
            now = hub_transport.now() - t0
            while schedule and schedule[0][0] <= now:
                _, kind, robot = schedule.pop(0)
                name = f"agent/{robot}/{incarnation[robot]}"
                if kind == 0:
                    procs[name].kill()
                    killed.add(name)
                else:
                    incarnation[robot] += 1
                    spawn_agent(robot)
            for name, p in procs.items():
                if name != "world" and name not in killed and p.poll() not in (None, 0):
                    failure = f"{name} exited with status {p.returncode}: {_tail(folder, name)}"
            if failure is not None:
                hub_transport.publish(stop_key, b"agent failed")
            time.sleep(0.02)
    except KeyboardInterrupt:
        failure = "interrupted"
    finally:
        hub_transport.publish(stop_key, b"launcher done")
        _reap(procs)
        hub_transport.close()
        for f in logs:
            f.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    wall_time = time.perf_counter() - wall
    if failure is not None and not world_json.exists():
        tmp.cleanup()
        return _launch_end(failure, status)
    world_metrics = json.loads(world_json.read_text())
    records = [json.loads(f.read_text()) for f in stats_files if f.exists()]
    tmp.cleanup()
    metrics = aggregate(world_metrics, records, wall_time)
    metrics["processes"] = 1 + M
    metrics["pids"] = sorted(p.pid for p in procs.values())
    metrics["kills"] = [{"robot": r, "t": t} for t, r in kills]
    metrics["restarts"] = [{"robot": r, "t": t} for t, r in restarts]
    metrics["async_margin_m"] = _margin(args)
    metrics["launch"] = {
        "loss": args.loss or 0.0,
        "delay_ms": args.delay or 0.0,
        "jitter_ms": args.jitter or 0.0,
        "seed": args.seed,
    }
    print_runtime(metrics)
    if args.json:
        json_out.write(args.json, metrics)
    return _launch_end(failure, 1)


def _launch_end(failure: str | None, status: int) -> int:
    """A launch's exit status: 0 without a ``failure``; Ctrl-C (``"interrupted"``) as every
    command ends on it; else the failure on one line and ``status``."""
    if failure is None:
        return 0
    if failure == "interrupted":
        return interrupted("sqp-formation: launch interrupted")
    print(f"sqp-formation: error: launch: {failure}", file=sys.stderr)
    return status


def _tail(folder: Path, name: str) -> str:
    """The last line a child wrote."""
    path = folder / f"{name.replace('/', '-')}.log"
    try:
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    except OSError:
        return "(no output)"
    return lines[-1] if lines else "(no output)"


def _reap(procs: dict, grace: float = 2.0) -> None:
    """Wait up to ``grace`` s for every child to exit, then SIGTERM, then SIGKILL."""
    import subprocess

    end = time.monotonic() + grace
    for p in procs.values():
        try:
            p.wait(timeout=max(end - time.monotonic(), 0.01))
        except subprocess.TimeoutExpired:
            pass
    for sig in ("terminate", "kill"):
        alive = [p for p in procs.values() if p.poll() is None]
        if not alive:
            return
        for p in alive:
            getattr(p, sig)()
        for p in alive:
            try:
                p.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                pass


def _number_list(text: str, field: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ConfigError(field, f"expected numbers separated by commas, got {text!r}") from None
    if not values:
        raise ConfigError(field, "expected at least one number")
    return values


def fault_trial(scenario_name: str, loss: float, delay_ms: float, jitter_ms: float, seed: int):
    """One run of the fault table: the metrics of ``run --async`` with these faults.

    Parameters
    ----------
    scenario_name : built-in scenario name or file
    loss : message loss probability
    delay_ms : fixed delay (ms)
    jitter_ms : jitter (ms)
    seed : seed of the phases and the faults
    """
    from sims.scenario import load_scenario
    from sims.world import run_virtual

    faults = FaultConfig(loss=loss, delay=delay_ms / 1e3, jitter=jitter_ms / 1e3, seed=seed)
    m, _, _ = run_virtual(load_scenario(scenario_name), faults, seed=seed)
    keep = (
        "reached",
        "collisions",
        "min_separation_m",
        "safety_intrusions",
        "travel_time_s",
        "mean_path_length_m",
        "realised_loss",
        "message_age_ms",
        "fallbacks",
        "wall_time_s",
    )
    return {
        "scenario": scenario_name,
        "loss": loss,
        "delay_ms": delay_ms,
        "seed": seed,
        **{k: m[k] for k in keep},
    }


def fault_table(rows: list[dict]) -> list[dict]:
    """Per (scenario, loss, delay) cell: runs, reached, collisions, min separation,
    intrusions and mean travel time of the reached runs.

    Parameters
    ----------
    rows : ``fault_trial`` results
    """
    import numpy as np

    cells: dict = {}
    for r in rows:
        cells.setdefault((r["scenario"], r["loss"], r["delay_ms"]), []).append(r)
    out = []
    for (name, loss, delay), runs in cells.items():
        times = [r["travel_time_s"] for r in runs if r["reached"]]
        seps = [r["min_separation_m"] for r in runs if r["min_separation_m"] is not None]
        out.append(
            {
                "scenario": name,
                "loss": loss,
                "delay_ms": delay,
                "runs": len(runs),
                "reached": sum(bool(r["reached"]) for r in runs),
                "collisions": sum(r["collisions"] for r in runs),
                "min_separation_m": min(seps) if seps else None,
                "safety_intrusions": sum(r["safety_intrusions"] for r in runs),
                "mean_travel_time_s": float(np.mean(times)) if times else None,
            }
        )
    return out


def fault_markdown(cells: list[dict]) -> str:
    """The fault table as markdown.

    Parameters
    ----------
    cells : ``fault_table`` rows
    """
    head = (
        "| scenario | loss | delay (ms) | reached | collisions | min separation (m) "
        "| safety intrusions | mean travel time (s) |\n|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for c in cells:
        sep = "n/a" if c["min_separation_m"] is None else f"{c['min_separation_m']:.3f}"
        tt = "n/a" if c["mean_travel_time_s"] is None else f"{c['mean_travel_time_s']:.2f}"
        lines.append(
            f"| {c['scenario']} | {100 * c['loss']:.0f} % | {c['delay_ms']:.0f} "
            f"| {c['reached']}/{c['runs']} | {c['collisions']} | {sep} "
            f"| {c['safety_intrusions']} | {tt} |"
        )
    return head + "\n".join(lines) + "\n"


def _faults_record(rows: list[dict], runs: int) -> dict:
    """``faults``'s JSON: the table's cells and the runs finished, and while fewer than
    ``runs`` are (interrupted, or still running) ``partial``: how many of how many."""
    record = {"cells": fault_table(rows), "runs": rows}
    if len(rows) < runs:
        record["partial"] = {"runs_finished": len(rows), "runs": runs}
    return record


def _faults(args) -> int:
    """``sqp-formation faults``: the fault table from the in-process transport."""
    from sims.scenario import load_scenario
    from sims.world import check_runtime_scenario

    names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
    if not names:
        raise ConfigError("scenarios", "expected scenario names separated by commas")
    for name in names:
        check_runtime_scenario(load_scenario(name))
    losses = [v / 100.0 for v in _number_list(args.losses, "loss")]
    delays = _number_list(args.delays, "delay")
    for loss in losses:
        if not 0 <= loss < 1:
            raise ConfigError("loss", f"must be percentages in [0, 100), got {100 * loss:g}")
    for delay in delays:
        if not delay >= 0:
            raise ConfigError("delay", f"must be >= 0 ms, got {delay:g}")
    if not args.jitter >= 0:
        raise ConfigError("jitter", f"must be >= 0 ms, got {args.jitter:g}")
    if not 1 <= args.seeds <= MAX_SEEDS:
        raise ConfigError("seeds", f"must be 1..{MAX_SEEDS}, got {args.seeds}")
    if args.workers < 1:
        raise ConfigError("workers", f"must be >= 1, got {args.workers}")
    jobs = [
        (name, loss, delay, args.jitter, seed)
        for name in names
        for loss in losses
        for delay in delays
        for seed in range(args.seeds)
    ]
    # with --json the file holds the finished runs, as run --seeds's does
    each_run = args.json is not None and len(jobs) > 1 and json_out.rewritable(args.json)
    kept = json_out.RunsFile(args.json if each_run else None, len(jobs), _faults_record)
    wall = time.perf_counter()
    # the pool, if any, ends before the file's last write and the message
    with kept.reporting("faults", "runs"), contextlib.ExitStack() as stack:
        if args.workers == 1:
            results = (fault_trial(*job) for job in jobs)
        else:
            pool = stack.enter_context(worker_pool(args.workers))  # not map: see worker_pool
            futures = [pool.submit(fault_trial, *job) for job in jobs]
            results = (future.result() for future in futures)
        for row in results:
            kept.add(row)
    rows = kept.runs
    cells = fault_table(rows)
    text = fault_markdown(cells)
    print(text, end="")
    print(f"{len(rows)} runs in {time.perf_counter() - wall:.0f} s")
    if not each_run and args.json:
        json_out.write(args.json, _faults_record(rows, len(jobs)))
    if args.markdown:
        args.markdown.write_text(text)
    return 0

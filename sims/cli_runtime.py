"""Command-line entry points of the real-time runtime (``docs/runtime.md``).

``launch`` (world plus one process per robot over Zenoh, wall clock), ``agent`` (one robot
alone, e.g. on another machine), ``world`` (the plant alone), ``faults`` (the fault table
from the in-process transport) and ``run --async`` (the asynchronous semantics on a virtual
clock). ``register`` adds them to the ``sqp-formation`` parser of ``sims.cli``.
"""

import argparse
import json
from pathlib import Path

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
    agent.set_defaults(func=_agent)

    world = subparsers.add_parser("world", help="run the simulated plant alone over Zenoh")
    cli._scenario_options(world, names)
    world.add_argument("--robots", type=int, help="robot count of the circle scenario")
    _zenoh_options(world)
    world.add_argument("--noise", type=int, default=0, help="process noise level 0, 1 or 2")
    world.add_argument("--seed", type=int, default=0, help="noise seed")
    world.add_argument("--world-rate", dest="world_rate", type=float, default=50.0, help="Hz")
    world.add_argument("--json", type=Path, help="write the metrics as JSON")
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


def _agent_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-message-age", type=float, help="drop plans older than this (s)")


def _zenoh_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", help="Zenoh listen endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="peer or hub")
    p.add_argument("--swarm", default="swarm", help="swarm name in the key expressions")


def _run(args) -> int:
    from sims import cli

    if not args.async_:
        if any(getattr(args, k) is not None for k in ("loss", "delay", "jitter")):
            raise ConfigError("async", "--loss, --delay and --jitter need --async")
        return cli._run(args)
    return run_async(args)


def _faults_from(args, seed: int = 0) -> FaultConfig:
    """The ``--loss``, ``--delay``, ``--jitter`` options (percent as a fraction, ms) checked."""
    loss = 0.0 if args.loss is None else args.loss
    delay = 0.0 if args.delay is None else args.delay
    jitter = 0.0 if args.jitter is None else args.jitter
    if not 0.0 <= loss < 1.0:
        raise ConfigError("loss", f"must be a probability in [0, 1), got {loss:g}")
    if not delay >= 0.0:
        raise ConfigError("delay", f"must be >= 0 ms, got {delay:g}")
    if not jitter >= 0.0:
        raise ConfigError("jitter", f"must be >= 0 ms, got {jitter:g}")
    return FaultConfig(loss=loss, delay=delay / 1e3, jitter=jitter / 1e3, seed=int(seed))


def _max_age(args) -> float | None:
    age = getattr(args, "max_message_age", None)
    if age is not None and not age > 0:
        raise ConfigError("max-message-age", f"must be > 0 s, got {age:g}")
    return age


def print_runtime(m: dict) -> None:
    """The runtime's lines after ``run``'s usual ones."""
    from sims import cli

    cli._print_run(m)
    age, st = m["message_age_ms"], m["agent_step_time_ms"]
    loss = m["realised_loss"]
    print(
        f"  runtime: deadline misses {m['deadline_misses']}, failed steps {m['failed_steps']}, "
        f"agent step {st['median']:.2f} ms median ({st['p95']:.2f} p95, {st['max']:.2f} max), "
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
    )
    metrics["controller"] = args.controller
    metrics["async"] = {
        "loss": faults.loss,
        "delay_ms": 1e3 * faults.delay,
        "jitter_ms": 1e3 * faults.jitter,
        "seed": args.seed,
    }
    print_runtime(metrics)
    if args.json:
        args.json.write_text(json.dumps(metrics, indent=2) + "\n")
    return 0


def _launch(args) -> int:
    raise ConfigError("launch", "not available yet")


def _agent(args) -> int:
    raise ConfigError("agent", "not available yet")


def _world(args) -> int:
    raise ConfigError("world", "not available yet")


def _faults(args) -> int:
    raise ConfigError("faults", "not available yet")

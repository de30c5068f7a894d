"""``sqp-formation fly`` (a scenario flown by Crazyflies through cflib) and
``sqp-formation virtual-crazyflie`` (virtual Crazyflies speaking CRTP over UDP to fly it
against first). ``register`` adds both to the parser of ``sims.cli``; ``docs/crazyflie.md``
describes them.
"""

import faulthandler
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np

from sims import json_out
from sims.cli_runtime import count, seconds, swarm_name
from sims.output_dirs import check_output_dir
from sqp_formation.errors import ConfigError

DEFAULT_CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "sqp-formation"


def register(subparsers) -> None:
    """Add ``fly`` and ``virtual-crazyflie`` to ``subparsers``."""
    from sims import cli

    fly = subparsers.add_parser("fly", help="fly a scenario with Crazyflies (cflib)")
    cli._scenario_options(fly, "swap4, pentagon, narrow_passage, ...")
    fly.add_argument(
        "--crazyflies", type=Path, required=True, help="swarm file (YAML, crazyflies.yaml style)"
    )
    fly.add_argument("--height", type=float, default=0.5, help="flight height (m)")
    fly.add_argument("--min-battery", type=float, default=3.7, help="pre-flight minimum (V)")
    fly.add_argument(
        "--start-tolerance", type=float, default=0.3, help="pre-flight: most off the start (m)"
    )
    fly.add_argument("--connect-timeout", type=seconds, default=5.0, help="per swarm (s)")
    fly.add_argument(
        "--margin",
        type=float,
        default=0.0,
        help="added to the controllers' safety distance (m), e.g. for the drones' tracking lag",
    )
    fly.add_argument("--setpoint-rate", type=float, default=20.0, help="setpoints per s (>= 10)")
    fly.add_argument(
        "--velocity-gain",
        type=float,
        default=1.5,
        help="K in v_cmd + K (v_cmd - v_measured), 0 for v_cmd alone (tuned on the virtual "
        "drones' 0.1 s lag; start real drones lower)",
    )
    fly.add_argument(
        "--estop", action="store_true", help="Ctrl-C stops the motors instead of landing"
    )
    fly.add_argument("--cache", type=Path, help=f"cflib TOC cache (default {DEFAULT_CACHE})")
    fly.add_argument("--duration", type=float, help="time limit after take-off (s)")
    fly.add_argument("--json", type=Path, help="write the metrics as JSON")
    fly.add_argument("--plot", type=Path, help="write the logged tracks to this PNG")
    fly.add_argument(
        "--bridge",
        action="store_true",
        help="no agents here: be the plant of `sqp-formation agent` processes over Zenoh",
    )
    fly.add_argument("--listen", help="with --bridge: Zenoh listen endpoint")
    fly.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    # the --bridge options default to None, so that one given without --bridge is refused
    fly.add_argument("--swarm", type=swarm_name, help="with --bridge: swarm name (swarm)")
    fly.add_argument("--clock", choices=["monotonic", "wall"], help="with --bridge (monotonic)")
    fly.add_argument(
        "--start-timeout", type=seconds, help="with --bridge: wait for the agents (s, 60)"
    )
    fly.set_defaults(func=_fly)

    virtual = subparsers.add_parser(
        "virtual-crazyflie", help="serve virtual Crazyflies over UDP (CRTP, cflib's udp://)"
    )
    virtual.add_argument("--count", type=int, required=True, help="number of drones")
    virtual.add_argument("--port", type=int, default=19850, help="UDP port of drone 0")
    virtual.add_argument("--host", default="127.0.0.1", help="address to bind")
    virtual.add_argument("--scenario", help="place drone i at the start of this scenario's robot i")
    virtual.add_argument("--tau", type=float, default=0.1, help="velocity lag (s)")
    virtual.add_argument("--loss", type=float, default=0.0, help="packet loss 0..1, every drone")
    virtual.add_argument(
        "--drop-link",
        action="append",
        default=[],
        metavar="ID@T",
        help="drone ID's link goes silent T s after its first velocity setpoint",
    )
    virtual.add_argument(
        "--battery", action="append", default=[], metavar="ID@V", help="battery at start (V)"
    )
    virtual.add_argument(
        "--sag", action="append", default=[], metavar="ID@V_PER_S", help="battery sag in flight"
    )
    virtual.add_argument(
        "--offset",
        action="append",
        default=[],
        metavar="ID@DX,DY",
        help="position estimate off the truth (m)",
    )
    virtual.add_argument("--seed", type=count, default=0, help="seed of the loss draws")
    virtual.add_argument("--duration", type=seconds, help="serve this long (s); default: until ^C")
    virtual.add_argument("--json", type=Path, help="write what the drones saw, on exit")
    virtual.set_defaults(func=_virtual)


# -- fly ----------------------------------------------------------------------------------
def _fly(args) -> int:
    from sims import cli
    from sims.formation_spec import plan_formation
    from sims.run_log import FormationPhase
    from sims.simulator import _apply_formation, _run_complete, obstacles_at
    from sqp_formation.controller import SQPController
    from sqp_formation.crazyflie.flight import Flight, FlightConfig, RecordingController
    from sqp_formation.crazyflie.swarm_file import check_covers, load_swarm_file
    from sqp_formation.runtime.agent import Agent, AgentConfig
    from sqp_formation.runtime.faults import FaultConfig
    from sqp_formation.runtime.transport import InProcessNetwork

    bridge_only = ("listen", "connect", "swarm", "clock", "start_timeout")
    given = [f"--{n.replace('_', '-')}" for n in bridge_only if getattr(args, n) not in (None, [])]
    if given and not args.bridge:
        raise ConfigError("bridge", f"{', '.join(given)} only with --bridge")
    for name, default in (("swarm", "swarm"), ("clock", "monotonic"), ("start_timeout", 60.0)):
        if getattr(args, name) is None:
            setattr(args, name, default)
    logging.getLogger("cflib").setLevel(logging.CRITICAL)  # its link errors are ours to report
    if hasattr(signal, "SIGUSR1"):  # `kill -USR1 PID` prints every thread's stack: a stuck
        faulthandler.register(signal.SIGUSR1, all_threads=True)  # flight can be diagnosed
    scenario = cli._load(args)
    if not any(s.split("=", 1)[0].strip() == "avoidance.safety_layer" for s in args.set):
        # on drones the safety layer is on unless asked off: it keeps the pairs apart by
        # construction where the drones' tracking lag eats the QP's margin (docs/crazyflie.md)
        scenario = scenario.with_settings(["avoidance.safety_layer=true"])
    if scenario.events:
        raise ConfigError("events", f"{scenario.name}: fly does not carry out formation events")
    M = len(scenario.robots)
    entries = load_swarm_file(args.crazyflies, robots=M)
    try:
        check_covers(entries, M)
    except ConfigError as err:
        raise ConfigError(f"{args.crazyflies.name}: {err.field}", err.problem) from None
    entries = sorted(entries, key=lambda e: e.robot)
    config = FlightConfig(
        height=args.height,
        min_battery=args.min_battery,
        start_tolerance=args.start_tolerance,
        setpoint_rate=args.setpoint_rate,
        velocity_gain=args.velocity_gain,
    )
    if args.connect_timeout is None or not args.connect_timeout > 0:
        raise ConfigError("connect-timeout", f"must be > 0 s, got {args.connect_timeout}")
    duration = scenario.duration if args.duration is None else args.duration
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError("duration", f"must be a finite number > 0 (s), got {duration}")
    try:
        from sqp_formation.crazyflie.cflib_adapter import CrazyflieSwarm
    except ImportError as err:
        raise ConfigError(
            "crazyflie", f"flying needs cflib ({err}): pip install 'sqp-formation[crazyflie]'"
        ) from None
    cache = args.cache or DEFAULT_CACHE / "cflib"
    check_output_dir("cache", cache)  # a typo found before any drone is connected

    from sims.world import runtime_config

    if not (math.isfinite(args.margin) and args.margin >= 0):
        raise ConfigError("margin", f"must be a number >= 0 (m), got {args.margin}")
    # the metrics keep the scenario's safety distance; the controllers keep a margin more
    cfg = runtime_config(scenario, args.margin)
    starts = np.array([r.start for r in scenario.robots], dtype=float)
    goals = np.array([r.goal for r in scenario.robots], dtype=float)
    bridge = _bridge_transport(args) if args.bridge else None
    plant = CrazyflieSwarm(entries, cache_dir=cache)
    flight = flog = None
    try:
        plant.connect(args.connect_timeout)
        plant.start_logging()
        if plant.reset_estimators():
            time.sleep(config.settle)
        controllers = [RecordingController(SQPController(cfg, g, i)) for i, g in enumerate(goals)]
        phases = []
        if args.bridge:  # the remote agents set their goals from the scenario's starts
            from sims.world import formation_setup

            goals, _, phases = formation_setup(scenario)
            phases = list(phases)
        elif scenario.formation is not None:
            measured = np.array([plant.state(i)[:2] for i in range(M)])
            plan = plan_formation(scenario.formation, measured, np.arange(M))
            goals = _apply_formation(plan, [c.controller for c in controllers], goals, scenario)
            phases.append(FormationPhase(0.0, plan.edges, plan.lengths))
        network = InProcessNetwork()
        period = cfg.mpc.dt
        # plans arrive half a period late: every agent steps on its neighbours' plans of the
        # previous step, as in the synchronous simulation (thesis Algorithm 1); delivered at
        # once, the agents stepped later in a tick would see this tick's plans of the earlier
        # ones, and pentagon then never settles (measured: 60 s, 14 intrusions)
        previous_step = FaultConfig(delay=period / 2)
        agents = [
            Agent(
                controllers[i],
                network.endpoint(f"agent{i}", previous_step),
                i,
                "fly",
                [j for j in range(M) if j != i],
                AgentConfig(period=period),
                obstacles=lambda t: obstacles_at(scenario.obstacles, t),
            )
            for i in range(M)
        ]

        def reached(states, active):
            return _run_complete(states, goals, active, scenario.goal_tolerance, phases)

        flight = Flight(
            plant,
            agents,
            network,
            network.endpoint("plant"),
            config,
            reached,
            duration,
            cfg.robot.safety_radius,
            estop_on_interrupt=args.estop,
        )
        with flight.signals():
            flight.preflight(starts[:, :2])
            print(
                f"{scenario.name}: {M} drones connected, pre-flight passed, taking off to "
                f"{config.height:g} m",
                flush=True,
            )
            if bridge is not None:
                flight.wait_for_agents(bridge, args.swarm, args.start_timeout)
                flog = flight.fly(lambda flog: flight.bridge(flog, bridge, args.swarm, period))
            else:
                flog = flight.fly()
    except KeyboardInterrupt:  # before the flight's own handler was installed: nothing flew
        print("sqp-formation: interrupted before take-off", file=sys.stderr)
        return 130
    finally:  # after a signal, do not wait for cflib's slow closing (it sent its zero setpoint)
        plant.close(timeout=1.0 if flight is not None and flight.signal_at is not None else 2.5)
        if bridge is not None:
            bridge.close()
    end = flight.down_at or time.monotonic()
    log = _run_log(scenario, flog, controllers, goals, phases)
    from sims.metrics import run_metrics

    metrics = run_metrics(log, cfg.mpc.input_weight)
    r_safety = scenario.controller.robot.safety_radius  # the scenario's, without the margin
    metrics["flight"] = _flight_summary(flight, flog, plant, end, r_safety)
    cli._print_run(metrics)
    _print_flight(metrics["flight"])
    if args.json:
        json_out.write(args.json, metrics)
    if args.plot:
        if log.formation:
            from sims import formation_plots

            formation_plots.plot_formation_snapshots(log, str(args.plot))
        else:
            from sims import plots

            plots.plot_snapshots(log, str(args.plot))
    return 130 if flog.outcome in ("estop",) or flight.signal_at is not None else 0


def _bridge_transport(args):
    """``fly --bridge``'s Zenoh session, opened first so the agents can join early."""
    from sqp_formation.runtime.zenoh_transport import ZenohTransport

    clock = time.time if args.clock == "wall" else time.monotonic
    listen = [args.listen] if args.listen else None
    return ZenohTransport("world", listen=listen, connect=args.connect, clock=clock)


def _run_log(scenario, flog, controllers, goals, phases):
    """The flight's control steps as a ``RunLog`` (logged states, the agents' commands)."""
    from sims.run_log import RunLog
    from sqp_formation.obstacles import obstacle_arrays

    cfg = scenario.controller
    M, N = len(scenario.robots), cfg.mpc.horizon
    T = len(flog.commands)
    states = list(flog.states)
    active = list(flog.active)
    if not states:
        raise ConfigError("flight", "no state was recorded")
    while len(states) < T + 1:
        states.append(states[-1])
        active.append(active[-1])
    states = np.array(states[: T + 1])
    nu = flog.commands[0].shape[1] if T else len(np.atleast_1d(controllers[0].u_max))
    commands = np.array(flog.commands).reshape(T, M, nu)
    plans = np.repeat(states[:T, :, None, :], N + 1, axis=2)
    step_time = np.full((T, M), np.nan)
    solver_time = np.full((T, M), np.nan)
    fallbacks = np.zeros((T, M), dtype=bool)
    statuses = np.full((T, M), "", dtype=object)
    for k, row in enumerate(flog.results):
        for i, res in enumerate(row):
            if res is None:
                continue
            plans[k, i] = res.plan_states
            step_time[k, i] = res.step_time
            solver_time[k, i] = res.solver_time
            fallbacks[k, i] = res.used_fallback
            statuses[k, i] = res.status.value
    times = np.array(flog.times[: T + 1] + [flog.times[-1]] * (T + 1 - len(flog.times)))
    centres0, velocities, radii = obstacle_arrays(scenario.obstacles)
    centres = centres0[None] + velocities[None] * times[:, None, None]
    packages = nbytes = 0
    for row in flog.results:
        for res in row:
            if res is not None and res.message is not None:
                packages, nbytes = res.message.packages, res.message.nbytes
    ran = ~np.isnan(step_time)
    reached = flog.outcome == "goal reached"
    return RunLog(
        name=scenario.name,
        dt=cfg.mpc.dt,
        times=times,
        states=states,
        commands=commands,
        plans=plans,
        goals=goals,
        obstacle_centres=centres,
        obstacle_radii=radii,
        robot_radius=cfg.robot.radius,
        safety_radius=cfg.robot.safety_radius,
        step_time=step_time[ran],
        solver_time=solver_time[ran],
        fallbacks=fallbacks,
        statuses=statuses,
        reached_step=T if reached else None,
        map_bounds=cfg.mpc.map_bounds,
        shared_indices=cfg.avoidance.policy.indices(N),
        shared_packages=packages,
        message_bytes=nbytes,
        solver=cfg.solver.backend,
        active=np.array(active[: T + 1]),
        formation=tuple(phases),
    )


def _flight_summary(flight, flog, plant, end: float, safety_radius: float) -> dict:
    """What the flight did: outcome, events, per-drone link figures, and the separation
    at the log rate (every logged sample, 50 Hz, while both drones were tracked)."""
    origin = flog.origin
    drones = flight.drone_stats(end)
    tracks = []
    for i, d in enumerate(drones):
        rows = np.array(plant.log_since(i, origin)).reshape(-1, 5)
        stop = math.inf if d["lost_at_s"] is None else origin + d["lost_at_s"]
        rows = rows[rows[:, 0] <= stop]
        tracks.append(rows)
    sep = _log_rate_separation(tracks)

    def rel(t):
        return None if t is None else float(t - origin)

    return {
        "outcome": flog.outcome,
        "origin_monotonic_s": float(origin),
        "signal_at_s": rel(flight.signal_at),
        "land_sent_at_s": rel(flight.land_sent_at),
        "estop_sent_at_s": rel(flight.estop_sent_at),
        "events": [(float(t - origin), text) for t, text in flog.events],
        "drones": drones,
        "log_rate_min_separation_m": sep,
        "log_rate_safety_intrusion": None if sep is None else bool(sep < 2 * safety_radius - 0.01),
        "min_setpoint_rate_hz": min(
            (d["setpoint_rate_hz"] for d in drones if d["setpoint_rate_hz"] is not None),
            default=None,
        ),
    }


def _log_rate_separation(tracks) -> float | None:
    """Smallest horizontal distance between two drones over their logged samples, each
    pair compared on the first drone's sample times (the other's track interpolated)."""
    best = math.inf
    for a in range(len(tracks)):
        for b in range(a + 1, len(tracks)):
            ta, tb = tracks[a], tracks[b]
            if len(ta) < 2 or len(tb) < 2:
                continue
            t = ta[:, 0]
            inside = (t >= tb[0, 0]) & (t <= tb[-1, 0])
            if not inside.any():
                continue
            xb = np.interp(t[inside], tb[:, 0], tb[:, 1])
            yb = np.interp(t[inside], tb[:, 0], tb[:, 2])
            d = np.hypot(ta[inside, 1] - xb, ta[inside, 2] - yb)
            best = min(best, float(d.min()))
    return None if best == math.inf else best


def _print_flight(f: dict) -> None:
    print(f"  flight: {f['outcome']}")
    for t, text in f["events"]:
        print(f"    {t:7.2f} s  {text}")
    for d in f["drones"]:
        rate = "n/a" if d["setpoint_rate_hz"] is None else f"{d['setpoint_rate_hz']:.1f} Hz"
        gap = "n/a" if d["setpoint_max_gap_s"] is None else f"{1e3 * d['setpoint_max_gap_s']:.0f}"
        quality = "n/a" if d["link_quality"] is None else f"{100 * d['link_quality']:.0f} %"
        lost = "" if d["lost_at_s"] is None else f", LOST at {d['lost_at_s']:.2f} s"
        print(
            f"  {d['name']}: setpoints {rate} (largest gap {gap} ms), link quality {quality}, "
            f"max state age {1e3 * d['max_state_age_s']:.0f} ms{lost}"
        )
    sep = f["log_rate_min_separation_m"]
    if sep is not None:
        print(f"  min separation at the log rate {sep:.3f} m")


# -- virtual-crazyflie ----------------------------------------------------------------------
def _per_drone(values: list[str], option: str, count: int, parse) -> dict[int, object]:
    out = {}
    for text in values:
        ident, sep, rest = text.partition("@")
        try:
            i = int(ident)
            if not sep or not 0 <= i < count:
                raise ValueError
            out[i] = parse(rest)
        except ValueError:
            raise ConfigError(
                option,
                f"expected ID@VALUE with ID in 0..{count - 1} and a finite VALUE "
                f"(not negative for times and voltages), got {text!r}",
            ) from None
    return out


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


def _nonneg(text: str) -> float:
    value = _finite(text)
    if value < 0:
        raise ValueError(text)
    return value


def _pair(text: str) -> tuple[float, float]:
    x, y = text.split(",")
    return _finite(x), _finite(y)


def virtual_specs(args):
    """The virtual drones of ``virtual-crazyflie``'s options."""
    from sims.virtual_crazyflie import DroneFaults, VirtualDroneSpec

    count = args.count
    if count < 1 or count > 64:
        raise ConfigError("count", f"must be 1..64, got {count}")
    if not 1024 <= args.port <= 65535 - count:
        raise ConfigError("port", f"must leave {count} ports in 1024..65535, got {args.port}")
    if not 0.0 <= args.loss < 1.0:
        raise ConfigError("loss", f"must be in [0, 1), got {args.loss}")
    if not 0 < args.tau < math.inf:
        raise ConfigError("tau", f"must be a finite time > 0 s, got {args.tau}")
    # times and voltages finite, times not negative (a NaN or -1 never fires)
    drops = _per_drone(args.drop_link, "drop-link", count, _nonneg)
    batteries = _per_drone(args.battery, "battery", count, _nonneg)
    sags = _per_drone(args.sag, "sag", count, _nonneg)
    offsets = _per_drone(args.offset, "offset", count, _pair)
    places = {}
    if args.scenario:
        from sims.scenario import load_scenario

        for i, r in enumerate(load_scenario(args.scenario).robots[:count]):
            places[i] = (
                r.start[0],
                r.start[1],
                math.degrees(r.start[2]) if len(r.start) > 2 else 0,
            )
    specs = []
    for i in range(count):
        x, y, yaw = places.get(i, (0.5 * i, 0.0, 0.0))
        faults = DroneFaults(
            loss=args.loss,
            drop_link_at=drops.get(i),
            battery=batteries.get(i, 4.1),
            sag=sags.get(i, 0.0),
            estimate_offset=offsets.get(i, (0.0, 0.0)),
            seed=args.seed + i,
        )
        specs.append(VirtualDroneSpec(args.port + i, (x, y), yaw, faults))
    return specs


def virtual_report(swarm) -> dict:
    """What the virtual drones saw: per drone its summary and its smallest distance to
    every other drone (over the run, and after any drone's link was dropped)."""
    drones = swarm.summary()
    whole = swarm.min_distances()
    drops = [t for d in drones for t, k in d["events"] if k == "link_dropped"]
    after = swarm.min_distances(after=min(drops)) if drops else None
    for i, d in enumerate(drones):
        d["min_distance_m"] = [None if math.isinf(v) else float(v) for v in whole[i]]
        if after is not None:
            d["min_distance_after_link_drop_m"] = [
                None if math.isinf(v) else float(v) for v in after[i]
            ]
    return {"drones": drones, "clock": "time.monotonic() (s)"}


def _virtual(args) -> int:
    from sims.virtual_crazyflie import VirtualPhysics, VirtualSwarm

    specs = virtual_specs(args)
    swarm = VirtualSwarm(specs, VirtualPhysics(tau=args.tau), host=args.host)
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            swarm.start()
        except OSError as err:
            last = args.port + args.count - 1
            # a name that does not resolve is the host's fault, a taken port the port's
            field = "host" if isinstance(err, socket.gaierror) else "port"
            raise ConfigError(
                field, f"cannot bind {args.host}:{args.port}..{last}: {err.strerror}"
            ) from None
        last = args.port + args.count - 1
        print(
            f"serving {args.count} virtual Crazyflies on udp://{args.host}:{args.port}"
            + (f" .. {last}" if args.count > 1 else ""),
            flush=True,
        )
        stop.wait(args.duration)
    finally:
        swarm.close()
        for s, handler in old.items():
            signal.signal(s, handler)
    if args.json:
        json_out.write(args.json, virtual_report(swarm))
    sys.stdout.flush()
    return 0

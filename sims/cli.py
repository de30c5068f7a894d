"""The ``sqp-formation`` command line.

Errors in what the user gave (scenario, options) end with one line on stderr naming the
field, and exit status 2.
"""

import argparse
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from sims import json_out
from sims.interrupts import ReportedInterrupt, interrupted
from sims.metrics import run_metrics, summarise_runs
from sims.output_dirs import check_output_dir, output_dir, output_file
from sims.scenario import MAX_SEEDS, builtin_names, load_scenario
from sqp_formation.errors import ConfigError, SqpFormationError

if TYPE_CHECKING:
    from sims.run_log import RunLog


class _Parser(argparse.ArgumentParser):
    """Errors in one line; the output paths of every command (``OUTPUT_PATHS``) checked as
    given, before ``Path`` normalises them."""

    def error(self, message):  # one line, exit status 2
        self.exit(2, f"{self.prog}: error: {message}\n")

    def add_argument(self, *names, **kwargs):
        if kwargs.get("type") is Path:  # also the options other modules register
            kwargs["type"] = next((OUTPUT_PATHS[n] for n in names if n in OUTPUT_PATHS), Path)
        return super().add_argument(*names, **kwargs)


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected integers separated by commas, got {text!r}"
        ) from None
    return values


def _scenario_options(p: argparse.ArgumentParser, names: str, horizons: bool = False) -> None:
    p.add_argument("scenario", help=f"built-in name ({names}) or a scenario .toml file")
    if horizons:
        p.add_argument(
            "--horizon", type=int, action="append", help="horizon(s) N; default 20 and 40"
        )
    else:
        p.add_argument("--horizon", type=int, help="prediction horizon N (steps)")
    p.add_argument("--sharing", help="position, full, exponential or uniform")
    p.add_argument("--rate", type=int, help="exponential sharing rate R")
    p.add_argument("--stride", type=int, help="uniform sharing stride s")
    p.add_argument("--avoidance", help="robot avoidance: buffered, one_sided, priority or off")
    p.add_argument("--no-avoidance", action="store_true", help="switch robot avoidance off")
    p.add_argument(
        "--alignment", choices=["skip", "interpolate"], help="steps a neighbour did not send"
    )
    p.add_argument(
        "--solver",
        help="QP solver: osqp (native, default), piqp, osqp+piqp (OSQP, and PIQP for the "
        "QPs OSQP has not solved in solver.handover_iterations) or one qpsolvers has",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a controller setting as the scenario file's [controller] table names it, e.g. "
        "solver.eps_rel=1e-4 or relaxation.robot.l1_weight=5000 (repeatable)",
    )


def _random_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--density", type=float, help="random: m^2 per robot (default 4)")
    p.add_argument("--obstacles", type=int, help="random: static obstacles (default 0)")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="sqp-formation", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    names = ", ".join(builtin_names())

    run = sub.add_parser("run", help="simulate a scenario in closed loop")
    _scenario_options(run, names)
    run.add_argument("--robots", type=int, help="robot count of circle and random")
    _random_options(run)
    run.add_argument(
        "--controller",
        default="qp",
        help="qp (convex, default), reference (nonlinear SLSQP) or bvc (baseline)",
    )
    run.add_argument("--noise", type=int, default=0, help="process noise level 0, 1 or 2")
    run.add_argument(
        "--seed", type=int, default=0, help="noise seed, and random's instance (first of --seeds)"
    )
    run.add_argument("--seeds", type=int, default=1, help="Monte Carlo runs, seeds seed..")
    run.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes stepping the robots, each a contiguous group (same results; default 1)",
    )
    run.add_argument("--plot", type=Path, help="write snapshot panels to this PNG")
    run.add_argument("--distance-plot", type=Path, help="write distances over time to this PNG")
    run.add_argument("--animate", type=Path, help="write an animated GIF")
    run.add_argument(
        "--formation-plot",
        type=Path,
        help="edge lengths over time (with --seeds: mean and min-max band) to this PNG",
    )
    run.add_argument(
        "--graph-plot", type=Path, help="the formation graph with Voronoi cells to this PNG"
    )
    run.add_argument("--json", type=Path, help="write the metrics as JSON")

    compare = sub.add_parser(
        "compare", help="convex (real-time iteration, converged) against the nonlinear reference"
    )
    _scenario_options(compare, names)
    compare.add_argument("--samples", type=int, default=6, help="open-loop sampled steps")
    compare.add_argument("--every", type=int, default=8, help="steps between samples")
    compare.add_argument("--json", type=Path, help="write all numbers as JSON")
    compare.add_argument("--plot", type=Path, help="write the comparison figure")

    bench = sub.add_parser("bench", help="time the control step on a scenario")
    _scenario_options(bench, names, horizons=True)
    bench.add_argument(
        "--robots", type=_int_list, help="robot counts of circle and random, e.g. 8,16,32"
    )
    _random_options(bench)
    bench.add_argument("--repeats", type=int, default=5, help="closed-loop runs per setting")
    bench.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes stepping the robots (as run --workers; phases then not measured)",
    )
    bench.add_argument(
        "--baseline",
        choices=["casadi", "casadi-jit"],
        help="also time the thesis's method with CasADi + IPOPT (needs casadi; -jit compiles "
        "its graph with a C compiler), alternating runs with ours, and print the ratio",
    )
    bench.add_argument(
        "--against",
        metavar="REV",
        help="also run this benchmark at git revision REV (exported from this checkout), "
        "alternating whole runs (REV first in odd rounds), and print the ratios of step "
        "medians per round, of the fastest rounds and of the per-step minima",
    )
    bench.add_argument(
        "--rounds",
        type=int,
        help="--against: alternated rounds (default 4: each side first in two)",
    )
    bench.add_argument("--json", type=Path, help="write the results as JSON")
    bench.add_argument("--markdown", type=Path, help="write the results as a markdown table")

    sweep = sub.add_parser(
        "sweep", help="Monte Carlo grid of trials, in parallel, resumable (results CSV)"
    )
    sweep.add_argument(
        "sweep", nargs="?", help="sweep file, or built-in full / quick; or use the grid flags"
    )
    sweep.add_argument("--scenarios", type=_str_list, help="grid: scenarios, e.g. swap2,swap4")
    sweep.add_argument(
        "--methods", type=_str_list, help="grid: position,full,exp2,exp3,uniform3,bvc"
    )
    sweep.add_argument("--horizons", type=_int_list, help="grid: horizons, e.g. 20,40")
    sweep.add_argument("--noise", type=_int_list, help="grid: noise levels, e.g. 0,1,2")
    sweep.add_argument("--seeds", type=int, help="grid: seeds per cell (default 10)")
    sweep.add_argument("--first-seed", type=int, help="grid: first seed (default 0)")
    sweep.add_argument(
        "--results", type=Path, help="results CSV to append to (default out/sweeps/NAME.csv)"
    )
    sweep.add_argument("--workers", type=int, help="local worker processes (default: CPUs)")
    sweep.add_argument("--scheduler", help="Dask scheduler address, e.g. tcp://127.0.0.1:8786")
    sweep.add_argument(
        "--retry-failed", action="store_true", help="rerun trials recorded with an error"
    )
    sweep.add_argument("--no-progress", action="store_true", help="no progress bar")

    report = sub.add_parser("report", help="markdown report with figures from sweep results")
    report.add_argument("results", type=Path, help="results CSV written by sweep")
    report.add_argument(
        "--out", type=Path, help="directory for report.md and figures (default: beside it)"
    )
    from sims import cli_runtime  # launch, agent, world, faults, run --async

    cli_runtime.register(sub)
    from sims import cli_tune  # tune

    cli_tune.register(sub)
    from sims import cli_fly  # fly, virtual-crazyflie

    cli_fly.register(sub)
    return p


def _str_list(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


OUTPUT_FILES = (
    "json",
    "markdown",
    "trace",
    "stats",
    "plot",
    "distance_plot",
    "animate",
    "formation_plot",
    "graph_plot",
)
"""The options that name a file a command writes (when it has them)."""

OUTPUT_PATHS = {
    **{f"--{name.replace('_', '-')}": output_file for name in OUTPUT_FILES},
    "--results": output_file,  # sweep's and tune's CSV
    "--out": output_dir,  # report's and tune's directory
    "--cache": output_dir,  # fly's cflib cache
}
"""The argparse type of each output path option declared ``type=Path``: refuses an empty
name, and a file name that ends in ``/`` (``sims.output_dirs.output_file``)."""

FIGURES = ("plot", "distance_plot", "formation_plot", "graph_plot")
"""Those written by matplotlib's ``savefig``, whose format is the file's suffix."""

ANIMATION_FORMATS = ("gif", "png", "webp")
"""The suffixes ``--animate`` writes: Pillow's animated formats (``plots.animate`` saves
through matplotlib's ``PillowWriter``; PNG is an animated PNG)."""


def _figure_formats() -> set[str]:
    try:
        from matplotlib.backend_bases import FigureCanvasBase
    except ImportError:  # the plot itself will say that matplotlib is missing
        return set()
    return set(FigureCanvasBase.get_supported_filetypes())


def check_output_files(args) -> None:
    """Refuse, before anything runs, an output file that cannot be written.

    A long run (a flight, a world with its agents) must not end by losing its results to a
    typo in a path. Each file named is opened for appending (created and removed again if
    it did not exist), so a missing directory, a directory given as the file, an
    unwritable place or a figure format matplotlib does not write is a ``ConfigError``
    naming the option.
    """
    formats = None
    for name in OUTPUT_FILES:
        value = getattr(args, name, None)
        if value is None:
            continue
        option = name.replace("_", "-")
        path = Path(value)
        if str(value) == "" or path.is_dir():
            raise ConfigError(option, f"needs a file name, got {str(value)!r}")
        suffix = path.suffix.lower().lstrip(".")
        if name in FIGURES:
            formats = _figure_formats() if formats is None else formats
            if formats and suffix not in formats:
                raise ConfigError(
                    option,
                    f"{path}: the suffix must be a figure format ({', '.join(sorted(formats))})",
                )
        if name == "animate" and suffix not in ANIMATION_FORMATS:
            raise ConfigError(
                option, f"{path}: the suffix must be one of {', '.join(ANIMATION_FORMATS)}"
            )
        existed = path.exists()
        try:
            with path.open("a"):
                pass
        except OSError as err:
            raise ConfigError(option, f"{path}: cannot be written ({err.strerror})") from None
        if not existed:
            path.unlink()


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # bench --against repeats them
    commands = {"run": _run, "compare": _compare, "sweep": _sweep, "report": _report}
    try:
        check_output_files(args)
        code = (getattr(args, "func", None) or commands.get(args.command, _bench))(args)
        sys.stdout.flush()  # inside the try: a reader gone by now is caught below
        return code
    except SqpFormationError as err:
        print(f"sqp-formation: error: {err}", file=sys.stderr)
        return 2
    except ReportedInterrupt:  # its line printed where it was caught (json_out.RunsFile)
        return 130
    except KeyboardInterrupt:  # Ctrl-C: one line, not a traceback through the solver
        return interrupted(f"sqp-formation: {args.command} interrupted")
    except BrokenPipeError:
        # the reader went away (e.g. `| head`): not an input error; stop quietly, and keep
        # Python from reporting the failed flush of stdout at exit
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except OSError as err:  # a file named on the command line that cannot be read or written
        where = f"{err.filename}: " if err.filename else ""
        print(f"sqp-formation: error: {where}{err.strerror or err}", file=sys.stderr)
        return 2


def _set_keys(args) -> set[str]:
    """The keys of the ``--set KEY=VALUE`` options given."""
    return {item.split("=", 1)[0].strip() for item in getattr(args, "set", None) or ()}


def _check_exclusive(args) -> None:
    """Options that contradict each other, instead of one of them silently winning."""
    keys = _set_keys(args)
    if getattr(args, "horizon", None) is not None and "horizon" in keys:
        raise ConfigError("horizon", "--horizon and --set horizon contradict each other")
    if getattr(args, "solver", None) is not None and "solver.backend" in keys:
        raise ConfigError("solver", "--solver and --set solver.backend contradict each other")
    if args.no_avoidance and args.avoidance is not None:
        raise ConfigError("avoidance", "--avoidance and --no-avoidance contradict each other")
    controller = getattr(args, "controller", "qp")
    if controller != "qp" and args.solver is not None:  # reference: SLSQP; bvc: a projection
        raise ConfigError("solver", f"only with --controller qp, not {controller}")
    if controller == "bvc" and args.sharing is not None:  # its cells need positions only
        raise ConfigError("sharing", "not with --controller bvc (it shares positions)")


def _load(args, robots=None, horizon=None, instance=None):
    _check_exclusive(args)
    family = {key: getattr(args, key, None) for key in ("density", "obstacles")}
    if args.scenario == "random":
        family["seed"] = instance
    scenario = load_scenario(args.scenario, robots=robots, **family).with_settings(args.set)
    mode = "off" if args.no_avoidance else args.avoidance
    interpolate = None if args.alignment is None else args.alignment == "interpolate"
    if args.solver is not None:
        from sqp_formation.qpsolvers_backend import check_solver_name

        scenario = scenario.with_solver(check_solver_name(args.solver))
    return scenario.with_overrides(
        horizon=args.horizon if horizon is None else horizon,
        sharing=args.sharing,
        rate=args.rate,
        stride=args.stride,
        mode=mode,
        interpolate=interpolate,
    )


def _run(args) -> int:
    if not 1 <= args.seeds <= MAX_SEEDS:
        raise ConfigError("seeds", f"must be 1..{MAX_SEEDS}, got {args.seeds}")
    if args.workers < 1:
        raise ConfigError("workers", f"must be >= 1, got {args.workers}")
    seeds = [args.seed + i for i in range(args.seeds)]
    if args.scenario == "random":  # one instance per seed
        scenarios = [_load(args, robots=args.robots, instance=seed) for seed in seeds]
    else:
        scenarios = [_load(args, robots=args.robots)] * len(seeds)
    factory = _controller_factory(args.controller)
    # with --seeds and --json the file holds the finished seeds, as a sweep's CSV does
    each_seed = args.json is not None and args.seeds > 1 and json_out.rewritable(args.json)
    kept = json_out.RunsFile(args.json if each_seed else None, args.seeds, _seeds_record)
    logs = []
    with kept.reporting("run", "seeds"):
        for seed, scenario in zip(seeds, scenarios, strict=True):
            log, metrics = _seed_run(args, scenario, seed, factory)
            logs.append(log)
            kept.add(metrics)
            _print_run(metrics, seeded=args.seeds > 1)
    runs = kept.runs
    first_log = logs[0]
    if args.seeds > 1:
        _print_summary(summarise_runs(runs))
    if not each_seed and args.json:
        json_out.write(args.json, _seeds_record(runs, args.seeds) if args.seeds > 1 else runs[0])
    if first_log.formation:
        from sims import formation_plots

        if args.formation_plot:
            if len(logs) > 1:
                formation_plots.plot_edge_length_band(logs, str(args.formation_plot))
            else:
                formation_plots.plot_edge_lengths(first_log, str(args.formation_plot))
        if args.graph_plot:
            formation_plots.plot_graph_generation(
                first_log.goals[:, :2],
                first_log.formation[0].edges,
                str(args.graph_plot),
                title=f"{first_log.name}: Delaunay formation graph and Voronoi cells at the goal",
            )
        if args.plot:
            formation_plots.plot_formation_snapshots(first_log, str(args.plot))
            args.plot = None
    elif args.formation_plot or args.graph_plot:
        raise ConfigError("formation", f"scenario {first_log.name!r} has no formation")
    if args.plot or args.animate or args.distance_plot:
        from sims import plots

        if args.plot:
            plots.plot_snapshots(first_log, str(args.plot))
        if args.distance_plot:
            if len(logs) > 1:
                plots.plot_distance_band(logs, str(args.distance_plot))
            else:
                plots.plot_distance(first_log, str(args.distance_plot))
        if args.animate:
            plots.animate(first_log, str(args.animate))
    return 0


def _seed_run(args, scenario, seed: int, factory) -> tuple["RunLog", dict]:
    """``run``'s closed loop with the noise of ``seed``: its ``RunLog`` and its metrics
    (``run_metrics`` and the command's own: workers, wall time in s, controller)."""
    from sims.noise import ProcessNoise
    from sims.simulator import simulate

    noise = ProcessNoise(args.noise, seed)
    started = time.perf_counter()
    log = simulate(scenario, controller_factory=factory, noise=noise, workers=args.workers)
    wall = time.perf_counter() - started
    metrics = run_metrics(log, scenario.controller.mpc.input_weight)
    simulated = log.times[-1] if len(log.times) > 1 else None
    metrics["workers"] = args.workers
    metrics["wall_time_s"] = wall  # the simulation alone (no loading, metrics, plots)
    metrics["wall_per_simulated_s"] = None if simulated is None else wall / simulated
    metrics["controller"] = args.controller
    if args.controller != "qp":  # its own solver: SLSQP, or the BVC projection
        metrics["solver"] = {"reference": "slsqp", "bvc": "projection"}[args.controller]
    return log, metrics


def _seeds_record(runs: list[dict], seeds: int) -> dict:
    """``run --seeds``'s JSON: the runs finished and their summary, and while fewer than
    ``seeds`` are (interrupted, or still running) ``partial``: how many of how many."""
    record = {"runs": runs, "summary": summarise_runs(runs)}
    if len(runs) < seeds:
        record["partial"] = {"seeds_finished": len(runs), "seeds": seeds}
    return record


def _controller_factory(name: str):
    """The controller class for ``--controller``."""
    if name == "qp":
        return None
    if name == "reference":
        from sqp_formation.reference import ReferenceController

        return ReferenceController
    if name == "bvc":
        from sqp_formation.bvc import BVCController

        return BVCController
    raise ConfigError("controller", f"must be one of 'qp', 'reference', 'bvc', got {name!r}")


def _fmt(value, unit="", digits=3):
    return "n/a" if value is None else f"{value:.{digits}f}{unit}"


def _percent(fraction):
    """``fraction`` in per cent; None (n/a, as strict JSON reads back NaN) stays None."""
    return None if fraction is None else 100 * fraction


def _print_run(m: dict, seeded: bool = False) -> None:
    tt = _fmt(m["travel_time_s"], " s", 1) if m["reached"] else "not reached"
    head = f"{m['scenario']}" + (f" seed {m['seed']}" if seeded else "")
    print(
        f"{head}: reached={m['reached']} travel time {tt}, mean path "
        f"{m['mean_path_length_m']:.3f} m, energy {m['energy']:.2f}, fallbacks {m['fallbacks']}"
    )
    line = (
        f"  control step {m['step_time_ms']['median']:.3f} ms median "
        f"({m['step_time_ms']['p95']:.3f} p95), {m['solver']} "
        f"{m['solver_time_ms']['median']:.3f} ms median"
    )
    if m["min_obstacle_clearance_m"] is not None:
        line += f", min obstacle clearance {m['min_obstacle_clearance_m']:.3f} m"
    print(line)
    if m.get("wall_per_simulated_s") is not None:
        workers = m["workers"]
        print(
            f"  wall time {m['wall_time_s']:.1f} s = {m['wall_per_simulated_s']:.2f} s per "
            f"simulated second ({workers} process{'es' if workers > 1 else ''} stepping robots)"
        )
    if m.get("formation_edges") is not None:
        print(
            f"  formation: {m['formation_edges']} edges, formed at "
            f"{_fmt(m['time_to_form_s'], ' s', 1)}, rms error "
            f"{_fmt(m['formation_rms_error_m'], ' m')}"
            f" (max {_fmt(m['formation_max_error_m'], ' m')}) after forming, final max error "
            f"{_fmt(m['final_formation_max_error_m'], ' m')} "
            f"({_fmt(_percent(m['final_formation_max_rel_error']), ' %', 1)})"
        )
    if m["robots"] > 1:
        print(
            f"  min separation {_fmt(m['min_separation_m'], ' m')}, safety intrusions "
            f"{m['safety_intrusions']}, collisions {m['collisions']}, shared "
            f"{m['shared_packages']} packages = {m['message_bytes']} bytes per message"
        )


def _print_summary(s: dict) -> None:
    print(
        f"summary over {s['runs']} runs: reached {s['reached']}/{s['runs']}, collisions "
        f"{s['collisions']}, safety intrusions {s['safety_intrusions']}, fallbacks "
        f"{s['fallbacks']}, mean path {_fmt(s['mean_path_length_m']['mean'], ' m')} "
        f"(sd {_fmt(s['mean_path_length_m']['sd'])}), travel time "
        f"{_fmt(s['travel_time_s']['mean'], ' s', 2)}, min separation "
        f"{_fmt(s['min_separation_m'])} m"
    )


def _compare(args) -> int:
    from sims.compare import (
        CONVERGED_SOLVER,
        closed_loop,
        open_loop,
        plot_comparison,
        summarise,
    )

    if args.samples < 1:
        raise ConfigError("samples", f"must be >= 1, got {args.samples}")
    if args.every < 1:
        raise ConfigError("every", f"must be >= 1, got {args.every}")
    scenario = _load(args)
    rows = open_loop(scenario, every=args.every, samples=args.samples)
    loops, logs = closed_loop(scenario)
    summary = summarise(rows, loops)
    print(
        f"{scenario.name}: open loop, {summary['samples']} robot problems "
        f"({summary['reference_solved']} solved by the reference)"
    )
    print(
        f"  {'controller':<11}{'cost gap med':>13}{'cost gap max':>13}{'viol max':>10}"
        f"{'max dist':>10}   (gap = true cost above the reference's; m)"
    )
    for name in ("rti", "converged"):
        v = summary[name]
        print(
            f"  {name:<11}{_pct(v['cost_gap_median']):>13}{_pct(v['cost_gap_max']):>13}"
            f"{v['violation_max_m']:>10.4f}{v['max_distance_to_reference_m']:>10.3f}"
        )
    conv = CONVERGED_SOLVER
    print(
        f"  (rti: one QP per step, {scenario.controller.solver.backend}; converged: SQP to a "
        f"fixed point, QPs by {conv['backend']} at {conv['eps_abs']:g})"
    )
    print(f"{scenario.name}: closed loop")
    print(
        f"  {'controller':<11}{'reached':>8}{'path m':>9}{'time s':>8}{'energy':>9}"
        f"{'min sep':>9}{'step ms':>9}{'fallb.':>7}"
    )
    for name, m in loops.items():
        sep = m["min_separation_m"]
        print(
            f"  {name:<11}{m['reached']!s:>8}{m['mean_path_length_m']:>9.3f}"
            f"{_fmt(m['travel_time_s'], '', 1):>8}{m['energy']:>9.2f}"
            f"{_fmt(sep):>9}{m['step_time_ms']['median']:>9.3f}{m['fallbacks']:>7}"
        )
    print(
        f"  path vs reference: rti {_pct(summary['rti']['closed_loop_path_gap'])}, converged "
        f"{_pct(summary['converged']['closed_loop_path_gap'])}; reference / rti step time "
        f"(medians, same run): {summary['speed_ratio_reference_over_rti']:.0f}x"
    )
    if args.json:
        json_out.write(args.json, {"open_loop": rows, "closed_loop": loops, "summary": summary})
    if args.plot:
        plot_comparison(rows, logs, str(args.plot))
    return 0


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:+.2f} %"


def _bench(args) -> int:
    from sims import bench

    if args.repeats < 1:
        raise ConfigError("repeats", f"must be >= 1, got {args.repeats}")
    if args.workers < 1:
        raise ConfigError("workers", f"must be >= 1, got {args.workers}")
    if args.baseline is not None and args.workers != 1:
        raise ConfigError(
            "baseline", f"times both in this process: needs --workers 1, got {args.workers}"
        )
    settings = _bench_settings(args)  # a bad scenario or setting fails here, before any run
    if args.against is not None:
        return _bench_against(args)
    if args.rounds is not None:
        raise ConfigError("rounds", "only with --against")
    baselines = []
    if args.baseline is None:
        rows = [bench.bench_scenario(s, args.repeats, args.workers) for s in settings]
    else:  # ours and the baseline alternately on every setting
        bench.baseline_factory(settings[0], args.baseline)  # casadi missing: before any run
        pairs = [bench.bench_baseline(s, args.repeats, args.baseline) for s in settings]
        rows, baselines = [p[0] for p in pairs], [p[1] for p in pairs]
    print(bench.table(rows))
    record = {"machine": bench.machine(), "results": rows}
    if baselines:
        print(bench.baseline_table(baselines))
        record["baselines"] = baselines
    if args.json:
        json_out.write(args.json, record)
    if args.markdown:
        text = bench.markdown(rows, record["machine"])
        args.markdown.write_text(text + (bench.baseline_markdown(baselines) if baselines else ""))
    return 0


def _bench_settings(args) -> list:
    """``bench``'s scenarios: every ``--robots`` count at every ``--horizon`` (20 with
    ``--robots``, else 20 and 40)."""
    settings = []
    _check_exclusive(args)  # here: --horizon is taken out of args below, before _load's check
    if "horizon" in _set_keys(args):  # the one --set gives
        horizons = [None]
    else:
        horizons = args.horizon or ([20] if args.robots else [20, 40])
    args.horizon = None  # applied per setting below
    for m in args.robots or [None]:
        base = _load(args, robots=m)
        for n in horizons:
            settings.append(base.with_overrides(horizon=n))
    return settings


def _bench_against(args) -> int:
    """``bench --against``: ``_bench``'s arguments, checked, run at a revision and here."""
    from sims import bench_against

    if args.baseline is not None:
        raise ConfigError("against", "compares two versions of ours: leave out --baseline")
    rounds = 4 if args.rounds is None else args.rounds
    argv = bench_against.without_options(args.argv[args.argv.index("bench") + 1 :])
    try:
        result = bench_against.compare(args.against, argv, rounds, args.scenario)
    except KeyboardInterrupt:
        return interrupted("sqp-formation: bench --against interrupted; nothing written")
    print(bench_against.table(result))
    if args.json:
        json_out.write(args.json, result)
    if args.markdown:
        args.markdown.write_text(bench_against.markdown(result))
    return 0


def _sweep(args) -> int:
    from sims.sweep import check_runner, run_sweep
    from sims.sweep_spec import load_sweep, parse_sweep

    flags = {
        "scenarios": args.scenarios,
        "methods": args.methods,
        "horizons": args.horizons,
        "noise": args.noise,
        "seeds": args.seeds,
        "first_seed": args.first_seed,
    }
    given = {k: v for k, v in flags.items() if v is not None}
    if args.sweep and given:
        raise ConfigError("sweep", "give a sweep file or grid flags (--scenarios ...), not both")
    if args.sweep:
        sweep = load_sweep(args.sweep)
    elif given:
        grid = {"noise": [0], "seeds": 10, **given}
        for key in ("scenarios", "methods"):
            if key not in grid:
                raise ConfigError(key, "missing (give --scenarios and --methods)")
        sweep = parse_sweep({"name": "sweep", "grid": [grid]})
    else:
        raise ConfigError("sweep", "give a sweep file (or full / quick) or grid flags")
    check_runner(args.workers, args.scheduler)
    results = args.results or Path("out/sweeps") / f"{sweep.name}.csv"
    try:
        outcome = run_sweep(
            sweep,
            results,
            workers=args.workers,
            scheduler=args.scheduler,
            retry_failed=args.retry_failed,
            progress=not args.no_progress,
        )
    except KeyboardInterrupt:
        return interrupted(
            f"sqp-formation: sweep interrupted; finished trials are in {results}, "
            "run the same command again to resume"
        )
    print(
        f"sweep {sweep.name}: {outcome.total} trials, {outcome.skipped} already done, "
        f"{outcome.ran} run now ({outcome.failed} failed) in {outcome.wall_time_s:.1f} s "
        f"-> {results}"
    )
    return 0


def _report(args) -> int:
    from sims.report import write_report

    out = args.out or args.results.with_suffix("")
    check_output_dir("out", out)
    path = write_report(args.results, out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The ``sqp-formation`` command line.

Errors in what the user gave (scenario, options) end with one line on stderr naming the
field, and exit status 2.
"""

import argparse
import json
import sys
from pathlib import Path

from sims.metrics import run_metrics
from sims.scenario import builtin_names, load_scenario
from sqp_formation.errors import SqpFormationError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit status 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="sqp-formation", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    names = ", ".join(builtin_names())

    run = sub.add_parser("run", help="simulate a scenario in closed loop")
    run.add_argument("scenario", help=f"built-in name ({names}) or a scenario .toml file")
    run.add_argument("--horizon", type=int, help="prediction horizon N (steps)")
    run.add_argument("--plot", type=Path, help="write snapshot panels to this PNG")
    run.add_argument("--distance-plot", type=Path, help="write distances over time to this PNG")
    run.add_argument("--animate", type=Path, help="write an animated GIF")
    run.add_argument("--json", type=Path, help="write the metrics as JSON")

    bench = sub.add_parser("bench", help="time the control step on a scenario")
    bench.add_argument("scenario", help=f"built-in name ({names}) or a scenario .toml file")
    bench.add_argument(
        "--horizon", type=int, action="append", help="horizon(s) N; default 20 and 40"
    )
    bench.add_argument("--repeats", type=int, default=5, help="closed-loop runs per horizon")
    bench.add_argument("--json", type=Path, help="write the results as JSON")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "run":
            return _run(args)
        return _bench(args)
    except SqpFormationError as err:
        print(f"sqp-formation: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"sqp-formation: error: {err.filename or ''}: {err.strerror}", file=sys.stderr)
        return 2


def _load(args):
    scenario = load_scenario(args.scenario)
    return scenario


def _run(args) -> int:
    scenario = _load(args)
    if args.horizon is not None:
        scenario = scenario.with_horizon(args.horizon)
    from sims.simulator import simulate

    log = simulate(scenario)
    metrics = run_metrics(log, scenario.controller.mpc.input_weight)
    _print_run(metrics)
    if args.json:
        args.json.write_text(json.dumps(metrics, indent=2) + "\n")
    if args.plot or args.animate or args.distance_plot:
        from sims import plots

        if args.plot:
            plots.plot_snapshots(log, str(args.plot))
        if args.distance_plot:
            plots.plot_distance(log, str(args.distance_plot))
        if args.animate:
            plots.animate(log, str(args.animate))
    return 0


def _print_run(m: dict) -> None:
    tt = f"{m['travel_time_s']:.1f} s" if m["travel_time_s"] is not None else "not reached"
    clearance = m["min_obstacle_clearance_m"]
    print(
        f"{m['scenario']}: reached={m['reached']} travel time {tt}, "
        f"mean path {m['mean_path_length_m']:.3f} m, energy {m['energy']:.2f}"
    )
    print(
        f"  control step {m['step_time_ms']['median']:.3f} ms median "
        f"({m['step_time_ms']['p95']:.3f} p95), OSQP {m['solver_time_ms']['median']:.3f} ms "
        f"median, fallbacks {m['fallbacks']}"
        + (f", min obstacle clearance {clearance:.3f} m" if clearance is not None else "")
    )


def _bench(args) -> int:
    from sims.bench import bench_scenario, machine

    scenario = _load(args)
    horizons = args.horizon or [20, 40]
    if args.repeats < 1:
        print("sqp-formation: error: --repeats: must be >= 1", file=sys.stderr)
        return 2
    rows = []
    print(
        f"{'scenario':<18}{'N':>4}{'step med':>10}{'step p95':>10}{'osqp med':>10}"
        f"{'osqp p95':>10}{'ratio':>7}   (ms, ratio = step/osqp medians)"
    )
    for n in horizons:
        row = bench_scenario(scenario.with_horizon(n), repeats=args.repeats)
        rows.append(row)
        st, so = row["step_time_ms"], row["solver_time_ms"]
        print(
            f"{row['scenario']:<18}{n:>4}{st['median']:>10.3f}{st['p95']:>10.3f}"
            f"{so['median']:>10.3f}{so['p95']:>10.3f}{row['overhead_ratio_median']:>7.2f}"
        )
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "results": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

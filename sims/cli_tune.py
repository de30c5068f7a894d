"""``sqp-formation tune``: the product of varied settings through the sweep engine, and
its report (``sims.tune``)."""

import argparse
from pathlib import Path

from sims.interrupts import interrupted
from sims.output_dirs import check_output_dir
from sqp_formation.errors import ConfigError


def _levels(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected noise levels separated by commas, got {text!r}"
        ) from None


def register(subparsers) -> None:
    """Add the ``tune`` command to the CLI's subparsers.

    Parameters
    ----------
    subparsers : the ``add_subparsers`` object of ``sims.cli``
    """
    p = subparsers.add_parser(
        "tune",
        help="vary settings (e.g. relaxation) over scenarios: table, Pareto front, plot",
    )
    p.add_argument(
        "scenario", nargs="*", help="built-in names, scenario files, or circleM (M robots)"
    )
    p.add_argument(
        "--sweep",
        help="instead of scenarios and --vary: a sweep file or built-in sweep (its grids' "
        "set axes are the settings), e.g. relaxation",
    )
    p.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="a setting as --set names it and its values, e.g. "
        "relaxation.robot.l1_weight=200,2000,20000 (repeatable: Cartesian product)",
    )
    p.add_argument("--seeds", type=int, help="seeds per cell (default 5)")
    p.add_argument("--first-seed", type=int, help="first seed (default 0)")
    p.add_argument(
        "--noise",
        type=_levels,
        nargs="+",
        metavar="L",
        help="noise levels, e.g. 0,1 or 0 1 (default 0)",
    )
    p.add_argument(
        "--tolerance",
        type=float,
        help="the recommendation's largest worst violation (mm; default 10)",
    )
    p.add_argument("--results", type=Path, help="results CSV (default out/tune/tune.csv)")
    p.add_argument("--out", type=Path, help="report directory (default: the CSV's name)")
    p.add_argument("--workers", type=int, help="local worker processes (default: CPUs)")
    p.add_argument("--scheduler", help="Dask scheduler address, e.g. tcp://127.0.0.1:8786")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--no-plot", action="store_true", help="no scatter plot (no matplotlib)")
    p.set_defaults(func=run_tune)


def run_tune(args) -> int:
    """Check everything, run the missing trials, write and print the report.

    Parameters
    ----------
    args : the parsed ``tune`` arguments
    """
    from sims.report_rows import load_rows
    from sims.sweep import check_runner, run_sweep
    from sims.tune import (
        DEFAULT_TOLERANCE_MM,
        build_report,
        parse_vary,
        recommendation_text,
        text_table,
        tune_sweep,
        write_report,
    )

    tolerance = DEFAULT_TOLERANCE_MM if args.tolerance is None else args.tolerance
    if not tolerance >= 0:
        raise ConfigError("--tolerance", f"must be >= 0 mm, got {args.tolerance}")
    check_runner(args.workers, args.scheduler, prefix="--")
    if args.sweep is not None:
        from sims.sweep_spec import load_sweep

        given = [
            name
            for name, value in (
                ("scenario", args.scenario),
                ("--vary", args.vary),
                ("--seeds", args.seeds),
                ("--first-seed", args.first_seed),
                ("--noise", args.noise),
            )
            if value
        ]
        if given:
            raise ConfigError("--sweep", f"give a sweep or {given[0]}, not both")
        sweep = load_sweep(args.sweep)
        default_results = Path("out/tune") / f"{sweep.name}.csv"
    else:
        noise = [level for group in (args.noise or [[0]]) for level in group]
        sweep = tune_sweep(
            args.scenario,
            parse_vary(args.vary),
            5 if args.seeds is None else args.seeds,
            noise,
            args.first_seed or 0,
        )
        default_results = Path("out/tune/tune.csv")
    results = args.results or default_results
    out = args.out or results.with_suffix("")
    check_output_dir("--out", out)  # before the trials: the report is written after them
    if not args.no_plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise ConfigError(
                "--no-plot", "the plot needs matplotlib: pip install 'sqp-formation[plots]'"
            ) from None
    try:
        outcome = run_sweep(
            sweep,
            results,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=not args.no_progress,
        )
    except KeyboardInterrupt:
        return interrupted(
            f"sqp-formation: tune interrupted; finished trials are in {results}, "
            "run the same command again to resume"
        )
    report = build_report(sweep, load_rows(results), tolerance)
    path = write_report(report, out, results, plot=not args.no_plot)
    print(
        f"tune: {outcome.total} trials ({outcome.skipped} already done, {outcome.ran} run now, "
        f"{outcome.failed} failed) in {outcome.wall_time_s:.1f} s -> {results}"
    )
    if report.uniform:
        print(text_table(report.overall))
    else:  # a sweep file's settings ran on different scenarios: compare within each
        for sc, summaries in report.per_scenario.items():
            print(f"{sc}:")
            print(text_table(summaries))
    print("(* on the Pareto front over worst violation, travel time and success; mm, s, ms)")
    print(recommendation_text(report))
    print(f"wrote {path}" + ("" if args.no_plot else f" and {out / 'pareto.png'}"))
    return 0

"""Markdown report of a sweep, beside the thesis's chapter 5: ``write_report(csv, out_dir)``.

The input is the results CSV of ``sims/sweep.py``, one row per trial. The report has

1. the grid covered (trials, errors, scenarios, methods, horizons, noise levels, seeds);
2. Tables 5.2–5.5 of the thesis with our numbers beside the published ones
   (:mod:`sims.thesis_numbers`);
3. box plots in the style of Figs. 5.1, 5.2 and 5.5 (one PNG each);
4. findings: each claim of the thesis with a verdict computed from the data by a stated rule;
5. every cell of the grid with its counts and means.

Error rows (``status = error``) are counted per cell and left out of every other number.
A success rate is ``reached/completed``: reached trials over trials that ran without error.
"""

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from sims import thesis_numbers
from sims.report_figures import FigureFile, _figures
from sims.report_findings import findings
from sims.report_rows import (
    METHOD_LABELS,
    METHOD_ORDER,
    SCENARIO_ORDER,
    Cell,
    Cells,
    Row,
    _cell,
    _cell_order,
    _mean,
    _ordered,
    _sd,
    group_cells,
    load_rows,
)

__all__ = ["load_rows", "write_report"]

TABLE_METHODS = ("position", "full", "exp2")

TIME_NOTE = (
    "Our times are the mean over completed trials of each trial's mean computation time per "
    "robot and control step: one warm-started convex QP solved by OSQP (real-time "
    "iteration). The thesis's times are CasADi/IPOPT solves of the nonlinear program on an "
    "Intel i7 at 2.4 GHz. Compare the ratios between methods, not the absolute values. "
    "Our cells read `packages · time · reached/completed · collisions` (plus errors when "
    "there were any); `—` means no trial in that cell."
)


# --- formatting ----------------------------------------------------------------------------


def _md_row(entries: Sequence[str]) -> str:
    """One markdown table row; ``|`` inside entries escaped, newlines made spaces."""
    cleaned = (" ".join(str(e).split("\n")).replace("|", "\\|") for e in entries)
    return "| " + " | ".join(cleaned) + " |"


def _md_table(head: Sequence[str], body: Iterable[Sequence[str]]) -> list[str]:
    """Lines of a markdown table."""
    return [_md_row(head), _md_row(["---"] * len(head)), *(_md_row(b) for b in body)]


def _packages(cell: Cell) -> str | None:
    """Packages per message of a cell's completed trials, e.g. ``6 pkg`` or ``6–7 pkg``."""
    v = sorted({r["shared_packages"] for r in cell.completed if r["shared_packages"] is not None})
    if not v:
        return None
    return f"{v[0]} pkg" if len(v) == 1 else f"{v[0]}–{v[-1]} pkg"


def _tail(cell: Cell) -> str:
    """``reached/completed · collisions`` (and errors if any) of a cell."""
    text = f"{cell.success()} · {cell.total('collisions')} coll"
    return f"{text} · {cell.errors} err" if cell.errors else text


def _ours(cell: Cell, value: str | None) -> str:
    """Our table entry: ``value · reached/completed · collisions``, ``—`` without trials."""
    if cell.trials == 0:
        return "—"
    if not cell.completed:
        return f"— ({cell.errors} err)"
    return f"{value if value is not None else '—'} · {_tail(cell)}"


def _ms(value: float | None) -> str | None:
    """A time in ms with two decimals; ``None`` stays ``None``."""
    return None if value is None else f"{value:.2f} ms"


def _our_sharing_entry(cell: Cell) -> str:
    """Packages and mean computation time of a cell, with its tail."""
    parts = [p for p in (_packages(cell), _ms(_mean(cell.completed, "step_time_mean_ms"))) if p]
    return _ours(cell, " · ".join(parts) if parts else None)


def _thesis_sharing_entry(packages: int, time_ms: float | None) -> str:
    """The thesis's packages and time, ``NA`` where it published none."""
    return f"{packages} pkg · {'NA' if time_ms is None else f'{time_ms:.2f} ms'}"


# --- tables --------------------------------------------------------------------------------


def _sharing_table(cells: Cells, table: dict, title: str) -> list[str]:
    """A Table 5.2/5.3/5.4-style comparison: packages and computation time per method."""
    scenario = table["scenario"]
    head = ["N", "noise"]
    for m in TABLE_METHODS:
        head += [f"{METHOD_LABELS[m]}: thesis", "ours"]
    body = []
    for (horizon, noise), times in sorted(table["comp_time_ms"].items()):
        entries = [str(horizon), str(noise)]
        for m in TABLE_METHODS:
            entries.append(_thesis_sharing_entry(table["packages"][horizon][m], times[m]))
            entries.append(_our_sharing_entry(_cell(cells, scenario, m, horizon, noise)))
        body.append(entries)
    return [f"### {title} — `{scenario}`", "", *_md_table(head, body), ""]


def _bvc_table(cells: Cells) -> list[str]:
    """Table 5.5: sampled MPC against BVC on the four-robot swap, noise 0."""
    table = thesis_numbers.TABLE_5_5
    scenario, mpc = table["scenario"], table["mpc"]
    keys = {"exp2": (mpc["horizon"], mpc["noise"]), "bvc": (0, mpc["noise"])}
    labels = {"exp2": f"MPC (exp2, N={mpc['horizon']})", "bvc": "BVC"}
    head = ["", "traveled path: thesis", "ours", "traveling time: thesis", "ours"]
    head += ["computation time: thesis", "ours"]
    body = []
    for method, (horizon, noise) in keys.items():
        cell = _cell(cells, scenario, method, horizon, noise)
        thesis = table["rows"][method]
        path = _mean(cell.reached, "mean_path_length_m")
        travel = _mean(cell.reached, "travel_time_s")
        body.append(
            [
                labels[method],
                f"{thesis['path_m']:.3f} m",
                _ours(cell, None if path is None else f"{path:.3f} m"),
                f"{thesis['travel_time_s']:.1f} s",
                _ours(cell, None if travel is None else f"{travel:.1f} s"),
                f"{thesis['comp_time_ms']:g} ms",
                _ours(cell, _ms(_mean(cell.completed, "step_time_mean_ms"))),
            ]
        )
    lines = [f"### Table 5.5: sampled MPC against BVC — `{scenario}`, noise {mpc['noise']}", ""]
    note = (
        "Path: mean over reached trials of the mean path per robot; traveling time: mean over "
        "reached trials of the time at which all robots were at their goals."
    )
    return [*lines, *_md_table(head, body), "", note, ""]


def _tables(cells: Cells) -> list[str]:
    """Section 2: the thesis's tables with our numbers beside them."""
    lines = ["## Thesis tables, ours beside", ""]
    lines += _sharing_table(cells, thesis_numbers.TABLE_5_2, "Table 5.2: two-robot swap")
    lines += _sharing_table(cells, thesis_numbers.TABLE_5_3, "Table 5.3: narrow passage")
    lines += _sharing_table(cells, thesis_numbers.TABLE_5_4, "Table 5.4: pentagon formation")
    lines += _bvc_table(cells)
    note = (
        "The thesis states no noise level for Tables 5.2, 5.4 and 5.5; we compare them with our "
        "noise-0 trials. "
    )
    return [*lines, note + TIME_NOTE, ""]


# --- figures and findings ------------------------------------------------------------------


def _figure_section(figures: list[FigureFile], skipped: list[str], out_dir: Path) -> list[str]:
    """Section 3: the figures, linked relative to the report."""
    lines = ["## Box plots", ""]
    for f in figures:
        rel = f.path.relative_to(out_dir).as_posix()
        lines += [f"![{f.path.stem}]({rel})", "", f"*{f.caption}*", ""]
    if skipped:
        lines += [f"No reached trials, so no figure, for: {'; '.join(skipped)}.", ""]
    return lines


def _findings_section(rows: list[Row]) -> list[str]:
    """Section 4: every finding with its rule, verdict and numbers."""
    lines = [
        "## Findings",
        "",
        "Each verdict is computed from the trials above by the rule given with it.",
        "",
    ]
    for f in findings(rows):
        lines += [f"### {f.key}. {f.claim}", "", f"Rule: {f.rule}.", ""]
        lines += [f"Verdict: **{f.verdict}** — {f.summary}.", ""]
        lines += [f"- {e}" for e in f.evidence]
        lines += [""] if f.evidence else []
    return lines


# --- overview ------------------------------------------------------------------------------


def _listing(values: Iterable[Any]) -> str:
    """Comma-separated values."""
    return ", ".join(str(v) for v in values)


def _header(rows: list[Row], cells: Cells, results_csv: Path) -> list[str]:
    """Section 1: what the sweep covered."""
    errors = sum(r["status"] == "error" for r in rows)
    seeds = [len({r["seed"] for r in c.rows}) for c in cells.values()]
    horizons = sorted({r["horizon"] for r in rows})
    note = " (0: BVC, no prediction)" if 0 in horizons else ""
    return [
        "# Sweep report",
        "",
        f"Results: `{results_csv.name}`.",
        "",
        f"- trials: {len(rows)} ({len(rows) - errors} completed, {errors} errors)",
        f"- scenarios: {_listing(_ordered((r['scenario'] for r in rows), SCENARIO_ORDER))}",
        f"- methods: {_listing(_ordered((r['method'] for r in rows), METHOD_ORDER))}",
        f"- horizons N: {_listing(horizons)}{note}",
        f"- noise levels: {_listing(sorted({r['noise'] for r in rows}))}",
        f"- cells (scenario × method × N × noise): {len(cells)}; "
        f"seeds per cell: {min(seeds)}–{max(seeds)}",
        "",
        "Error trials are counted per cell (`err`) and left out of every other number. A "
        "success rate is reached/completed: trials in which every robot reached its goal over "
        "trials that ran without error.",
        "",
    ]


def _error_section(rows: list[Row]) -> list[str]:
    """The distinct error messages, with how many trials ended with each."""
    by_message: dict[str, list[str]] = {}
    for r in rows:
        if r["status"] == "error":
            by_message.setdefault(r["error"] or "(no message)", []).append(r["trial_id"])
    if not by_message:
        return []
    body = [
        [str(len(ids)), ids[0], message]
        for message, ids in sorted(by_message.items(), key=lambda item: -len(item[1]))
    ]
    return ["## Errors", "", *_md_table(["trials", "first trial", "error"], body), ""]


def _mean_sd(rows: list[Row], column: str, digits: int) -> str:
    """``mean ± sd`` of a column, ``—`` without values."""
    mean, sd = _mean(rows, column), _sd(rows, column)
    if mean is None:
        return "—"
    return f"{mean:.{digits}f}" if sd is None else f"{mean:.{digits}f} ± {sd:.{digits}f}"


def _cells_section(cells: Cells) -> list[str]:
    """Section 5: every cell with its counts and means."""
    head = ["scenario", "method", "N", "noise", "trials", "err", "reached", "coll"]
    head += ["intrusions", "fallbacks", "path (m)", "travel (s)", "comp (ms)", "energy"]
    body = []
    for (s, m, h, z), c in sorted(cells.items(), key=lambda item: _cell_order(item[0])):
        body.append(
            [s, m, str(h), str(z), str(c.trials), str(c.errors), c.success()]
            + [str(c.total(k)) for k in ("collisions", "safety_intrusions", "fallbacks")]
            + [
                _mean_sd(c.reached, "mean_path_length_m", 3),
                _mean_sd(c.reached, "travel_time_s", 1),
                _mean_sd(c.completed, "step_time_mean_ms", 3),
                _mean_sd(c.reached, "energy", 2),
            ]
        )
    intro = (
        "Path, travel time and energy over reached trials, computation time over completed "
        "trials; mean ± sample sd."
    )
    return ["## All cells", "", intro, "", *_md_table(head, body), ""]


def write_report(results_csv: Path, out_dir: Path) -> Path:
    """Write ``out_dir/report.md`` and its PNG figures from a sweep results CSV.

    Parameters
    ----------
    results_csv : the sweep's results CSV (see :func:`load_rows`).
    out_dir : where the report and figures go; created if missing.

    Returns
    -------
    The path of ``report.md``.

    Raises
    ------
    ConfigError
        If the CSV is missing, lacks a required column, has a bad value or no rows.
    """
    results_csv, out_dir = Path(results_csv), Path(out_dir)
    rows = load_rows(results_csv)
    cells = group_cells(rows)
    out_dir.mkdir(parents=True, exist_ok=True)
    figures, skipped = _figures(rows, out_dir)
    lines = [
        *_header(rows, cells, results_csv),
        *_error_section(rows),
        *_tables(cells),
        *_figure_section(figures, skipped, out_dir),
        *_findings_section(rows),
        *_cells_section(cells),
    ]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path

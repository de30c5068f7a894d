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

import csv
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")

import matplotlib.pyplot as plt
from matplotlib.patches import Patch

from sims import thesis_numbers
from sqp_formation.errors import ConfigError

Row = dict[str, Any]
CellKey = tuple[str, str, int, int]  # scenario, method, horizon, noise

COLUMN_TYPES: dict[str, type] = {
    "trial_id": str,
    "scenario": str,
    "method": str,
    "horizon": int,
    "noise": int,
    "seed": int,
    "status": str,
    "error": str,
    "reached": bool,
    "travel_time_s": float,
    "mean_path_length_m": float,
    "energy": float,
    "step_time_mean_ms": float,
    "step_time_median_ms": float,
    "step_time_p95_ms": float,
    "solver_time_mean_ms": float,
    "collisions": int,
    "safety_intrusions": int,
    "min_separation_m": float,
    "fallbacks": int,
    "deadlock": bool,
    "shared_packages": int,
    "message_bytes": int,
    "robots": int,
    "steps": int,
    "wall_time_s": float,
    "formation_rms_error_m": float,
    "stalled_at_s": float,
    "worker": str,
}
KEY_COLUMNS = ("trial_id", "scenario", "method", "horizon", "noise", "seed", "status")
REQUIRED_COLUMNS = (
    *KEY_COLUMNS,
    "error",
    "reached",
    "travel_time_s",
    "mean_path_length_m",
    "energy",
    "step_time_mean_ms",
    "collisions",
    "safety_intrusions",
    "fallbacks",
    "deadlock",
    "shared_packages",
)
STATUSES = ("ok", "error")

METHOD_ORDER = ("position", "full", "exp2", "exp3", "uniform3", "bvc")
METHOD_LABELS = {
    "position": "position",
    "full": "full trajectory",
    "exp2": "sampled R=2 (exp2)",
    "exp3": "sampled R=3 (exp3)",
    "uniform3": "uniform s=3",
    "bvc": "BVC",
}
SCENARIO_ORDER = ("swap2", "narrow_passage", "pentagon", "swap4")
TABLE_METHODS = ("position", "full", "exp2")
SAMPLING_METHODS = ("full", "uniform3", "exp2", "exp3")
TRAJECTORY_METHODS = ("full", "exp2")

PATH_TOLERANCE = 0.03  # exp2 may be this much longer than full (relative) for claim a
PANELS = (
    ("mean_path_length_m", "mean path length per robot (m)", "Traveled path"),
    ("step_time_mean_ms", "computation time (ms per robot-step)", "Computation time"),
    ("energy", "energy Σ uᵀRu", "Energy"),
)
_DPI = 110

HOLDS = "holds"
DOES_NOT_HOLD = "does not hold"
NOT_ENOUGH = "not enough data"

TIME_NOTE = (
    "Our times are the mean over completed trials of each trial's mean computation time per "
    "robot and control step: one warm-started convex QP solved by OSQP (real-time "
    "iteration). The thesis's times are CasADi/IPOPT solves of the nonlinear program on an "
    "Intel i7 at 2.4 GHz. Compare the ratios between methods, not the absolute values. "
    "Our cells read `packages · time · reached/completed · collisions` (plus errors when "
    "there were any); `—` means no trial in that cell."
)


@dataclass(frozen=True)
class Cell:
    """The trials of one (scenario, method, horizon, noise) combination."""

    rows: tuple[Row, ...] = ()

    @property
    def trials(self) -> int:
        """Number of trials, errors included."""
        return len(self.rows)

    @property
    def errors(self) -> int:
        """Number of trials that ended with an error."""
        return sum(r["status"] == "error" for r in self.rows)

    @property
    def completed(self) -> list[Row]:
        """Trials that ran without error."""
        return [r for r in self.rows if r["status"] == "ok"]

    @property
    def reached(self) -> list[Row]:
        """Completed trials in which every robot reached its goal."""
        return [r for r in self.completed if r["reached"]]

    def total(self, column: str) -> int:
        """Sum of an integer ``column`` over completed trials (missing values skipped)."""
        return int(sum(r[column] for r in self.completed if r[column] is not None))

    def success(self) -> str:
        """``reached/completed``."""
        return f"{len(self.reached)}/{len(self.completed)}"


Cells = dict[CellKey, Cell]


@dataclass(frozen=True)
class Finding:
    """A thesis claim, the rule that decides it, the verdict and the numbers behind it."""

    key: str
    claim: str
    rule: str
    verdict: str
    summary: str
    evidence: tuple[str, ...] = ()


@dataclass(frozen=True)
class FigureFile:
    """A figure written to disk and its caption."""

    path: Path
    caption: str


# --- reading -------------------------------------------------------------------------------


def _parse(text: str | None, kind: type) -> Any:
    """Convert one CSV string to ``kind``; empty or absent gives ``None``.

    Raises
    ------
    ValueError
        If ``text`` is not a valid ``kind``.
    """
    if text is None or text.strip() == "":
        return None
    text = text.strip()
    if kind is bool:
        lowered = text.lower()
        if lowered not in ("true", "false"):
            raise ValueError(f"expected True or False, got {text!r}")
        return lowered == "true"
    return kind(text)


def _typed_row(raw: dict[str | None, Any], line: int) -> Row:
    """Typed values of one CSV record (``line`` is its line number, for messages)."""
    if None in raw:
        raise ConfigError("results_csv", f"line {line} has more values than the header")
    row: Row = {}
    for column, text in raw.items():
        kind = COLUMN_TYPES.get(column, str)
        try:
            row[column] = _parse(text, kind)
        except ValueError as err:
            raise ConfigError(f"results_csv.{column}", f"line {line}: {err}") from None
    for column in KEY_COLUMNS:
        if row[column] is None:
            raise ConfigError(f"results_csv.{column}", f"line {line}: empty")
    if row["status"] not in STATUSES:
        raise ConfigError(
            "results_csv.status", f"line {line}: expected 'ok' or 'error', got {row['status']!r}"
        )
    return row


def load_rows(path: Path | str) -> list[Row]:
    """Read a sweep results CSV into typed rows.

    Parameters
    ----------
    path : the CSV written by the sweep (header row, one row per trial).

    Returns
    -------
    One dict per trial: known columns as ``int``, ``float``, ``bool`` or ``str``
    (see ``COLUMN_TYPES``), unknown columns as ``str``; empty values as ``None``.

    Raises
    ------
    ConfigError
        ``results_csv`` if the file is missing, empty or has no trial rows;
        ``results_csv.<column>`` if a required column is missing or a value does not parse.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError("results_csv", f"no such file: {path}")
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        header = reader.fieldnames
        if not header:
            raise ConfigError("results_csv", f"{path} is empty (expected a header row)")
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise ConfigError(
                f"results_csv.{missing[0]}",
                f"column missing from {path} (missing: {', '.join(missing)})",
            )
        rows = [_typed_row(raw, reader.line_num) for raw in reader]
    if not rows:
        raise ConfigError("results_csv", f"{path} has a header but no trial rows")
    return rows


# --- grouping and statistics ------------------------------------------------------------------


def _ordered(names: Iterable[str], order: Sequence[str]) -> list[str]:
    """Distinct ``names``, those in ``order`` first in that order, the rest alphabetically."""
    distinct = set(names)
    known = [n for n in order if n in distinct]
    return known + sorted(distinct - set(known))


def group_cells(rows: Iterable[Row]) -> Cells:
    """Trials grouped by (scenario, method, horizon, noise)."""
    grouped: dict[CellKey, list[Row]] = {}
    for r in rows:
        key = (r["scenario"], r["method"], r["horizon"], r["noise"])
        grouped.setdefault(key, []).append(r)
    return {key: Cell(tuple(v)) for key, v in grouped.items()}


def _cell(cells: Cells, scenario: str, method: str, horizon: int, noise: int) -> Cell:
    """The cell of a key, empty when the sweep has no such trial."""
    return cells.get((scenario, method, horizon, noise), Cell())


def _values(rows: Iterable[Row], column: str) -> np.ndarray:
    """The non-missing values of ``column`` as floats."""
    return np.array([r[column] for r in rows if r[column] is not None], dtype=float)


def _mean(rows: Iterable[Row], column: str) -> float | None:
    """Mean of the non-missing values of ``column``; ``None`` when there are none."""
    v = _values(rows, column)
    return float(v.mean()) if v.size else None


def _sd(rows: Iterable[Row], column: str) -> float | None:
    """Sample standard deviation (ddof 1) of ``column``; ``None`` below two values."""
    v = _values(rows, column)
    return float(v.std(ddof=1)) if v.size >= 2 else None


def _pair_keys(
    cells: Cells, first: str, second: str, noises: Sequence[int] | None = None
) -> list[tuple[str, int, int]]:
    """(scenario, horizon, noise) combinations run with both methods, in report order."""
    have = [{(s, h, z) for (s, m, h, z) in cells if m == name} for name in (first, second)]
    keys = have[0] & have[1]
    if noises is not None:
        keys = {k for k in keys if k[2] in noises}
    return sorted(keys, key=_key_order)


def _key_order(key: tuple[str, int, int]) -> tuple[int, str, int, int]:
    """Sort key of a (scenario, horizon, noise): thesis scenarios first, in thesis order."""
    scenario, horizon, noise = key
    rank = SCENARIO_ORDER.index(scenario) if scenario in SCENARIO_ORDER else len(SCENARIO_ORDER)
    return rank, scenario, horizon, noise


def _cell_order(key: CellKey) -> tuple:
    """Sort key of a cell: scenario, horizon and noise as :func:`_key_order`, then method."""
    scenario, method, horizon, noise = key
    rank = METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER)
    return (*_key_order((scenario, horizon, noise)), rank, method)


def _where(scenario: str, horizon: int, noise: int | None = None) -> str:
    """Short label of a cell, e.g. ``swap2 N=20 noise 1``."""
    text = f"{scenario} N={horizon}"
    return text if noise is None else f"{text} noise {noise}"


# --- formatting ------------------------------------------------------------------------------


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


# --- tables ----------------------------------------------------------------------------------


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


# --- figures ---------------------------------------------------------------------------------


def _plot_boxes(
    groups: dict[str, dict[int, Cell]], level_name: Callable[[int], str], title: str, path: Path
) -> None:
    """Write a three-panel box plot: per method (x), one box per level, reached trials only."""
    methods = list(groups)
    levels = sorted({level for by_level in groups.values() for level in by_level})
    width = 0.8 / len(levels)
    colours = matplotlib.colormaps["tab10"]
    fig, axes = plt.subplots(1, len(PANELS), figsize=(5.0 * len(PANELS), 4.6), layout="constrained")
    for ax, (column, ylabel, name) in zip(axes, PANELS, strict=True):
        for j, level in enumerate(levels):
            offset = (j - (len(levels) - 1) / 2) * width
            for i, method in enumerate(methods):
                data = _values(groups[method].get(level, Cell()).reached, column)
                if data.size == 0:
                    continue
                ax.boxplot(
                    [data],
                    positions=[i + offset],
                    widths=0.85 * width,
                    whis=(0, 100),
                    patch_artist=True,
                    manage_ticks=False,
                    boxprops={"facecolor": colours(j % 10)},
                    medianprops={"color": "black"},
                )
        ax.set_xticks(range(len(methods)), [METHOD_LABELS.get(m, m) for m in methods])
        ax.tick_params(axis="x", labelrotation=20)
        ax.set_xlim(-0.6, len(methods) - 0.4)
        ax.set_ylabel(ylabel)
        ax.set_title(name)
        ax.grid(axis="y", alpha=0.3)
    handles = [
        Patch(facecolor=colours(j % 10), label=level_name(lv)) for j, lv in enumerate(levels)
    ]
    fig.legend(handles=handles, loc="outside right center")
    fig.suptitle(title)
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)


def _reach_text(groups: dict[str, dict[int, Cell]], level_name: Callable[[int], str]) -> str:
    """Reached/completed per box, e.g. ``position: noise 0 9/10, noise 1 8/10``."""
    parts = []
    for method, by_level in groups.items():
        boxes = ", ".join(f"{level_name(lv)} {c.success()}" for lv, c in sorted(by_level.items()))
        parts.append(f"{METHOD_LABELS.get(method, method)}: {boxes}")
    return "; ".join(parts)


def _figure(
    groups: dict[str, dict[int, Cell]],
    level_name: Callable[[int], str],
    title: str,
    path: Path,
) -> FigureFile | None:
    """Plot ``groups`` if any box has data, and caption the figure.

    A method with trials but none reached keeps its place on the axis (and its 0/n in the
    caption); a method without trials is left out.
    """
    groups = {m: g for m, g in groups.items() if g}
    if not any(c.reached for g in groups.values() for c in g.values()):
        return None
    _plot_boxes(groups, level_name, title, path)
    caption = (
        f"{title}. Boxes from the lower to the upper quartile with a line at the median; "
        "whiskers at the range (min–max), as in the thesis. Only trials that completed "
        "without error and reached the goals are in the boxes (all three panels); "
        f"reached/completed per box: {_reach_text(groups, level_name)}."
    )
    return FigureFile(path, caption)


def _horizon_for(cells: Cells, scenario: str, method: str, horizon: int) -> int:
    """``horizon``, or 0 for a method run only without prediction (BVC)."""
    runs = {h for (s, m, h, _) in cells if s == scenario and m == method}
    return 0 if horizon not in runs and 0 in runs else horizon


def figure_against_noise(
    rows: Iterable[Row],
    path: Path,
    scenario: str,
    horizon: int,
    methods: Sequence[str] | None = None,
    figure: str = "Fig. 5.1",
) -> FigureFile | None:
    """Fig. 5.1/5.5 style: path, computation time and energy per method against noise level.

    Parameters
    ----------
    rows : typed trial rows (:func:`load_rows`).
    path : the PNG to write.
    scenario, horizon : the slice shown; a method run without prediction (BVC, horizon 0)
        is shown at any ``horizon``.
    methods : the methods, in order; default every method with trials in the slice.
    figure : the thesis figure imitated, for the title.

    Returns
    -------
    The figure and its caption, or ``None`` (nothing written) when no box has data.
    """
    cells = group_cells(rows)
    present = {m for (s, m, h, _) in cells if s == scenario and h in (horizon, 0)}
    chosen = list(methods) if methods is not None else _ordered(present, METHOD_ORDER)
    groups: dict[str, dict[int, Cell]] = {}
    for m in chosen:
        h = _horizon_for(cells, scenario, m, horizon)
        groups[m] = {z: c for (s, mm, hh, z), c in cells.items() if (s, mm, hh) == (scenario, m, h)}
    title = f"{figure} style: {scenario}, N = {horizon}, against noise level"
    return _figure(groups, lambda z: f"noise {z}", title, path)


def figure_against_horizon(
    rows: Iterable[Row],
    path: Path,
    scenario: str,
    noise: int | None = None,
    methods: Sequence[str] | None = None,
) -> FigureFile | None:
    """Fig. 5.2 style: path, computation time and energy per method against horizon N.

    Parameters
    ----------
    rows : typed trial rows (:func:`load_rows`).
    path : the PNG to write.
    scenario : the scenario shown.
    noise : the noise level shown; default 0, or the lowest level with reached trials.
    methods : the methods, in order; default every method run with a prediction horizon.

    Returns
    -------
    The figure and its caption, or ``None`` (nothing written) when no box has data.
    """
    cells = {k: c for k, c in group_cells(rows).items() if k[0] == scenario and k[2] > 0}
    if noise is None:
        levels = sorted({k[3] for k, c in cells.items() if c.reached})
        if not levels:
            return None
        noise = 0 if 0 in levels else levels[0]
    chosen = list(methods) if methods is not None else _ordered({k[1] for k in cells}, METHOD_ORDER)
    groups = {m: {k[2]: c for k, c in cells.items() if k[1] == m and k[3] == noise} for m in chosen}
    title = f"Fig. 5.2 style: {scenario}, noise {noise}, against prediction horizon"
    return _figure(groups, lambda h: f"N = {h}", title, path)


def _figures(rows: list[Row], out_dir: Path) -> tuple[list[FigureFile], list[str]]:
    """Write every figure the data allows; also name those skipped for want of data."""
    specs: list[tuple[str, Callable[[], FigureFile | None]]] = [
        (
            "Fig. 5.1 style, swap2 at N = 20",
            lambda: figure_against_noise(rows, out_dir / "fig5_1_swap2.png", "swap2", 20),
        ),
        (
            "Fig. 5.1 style, swap4 at N = 20",
            lambda: figure_against_noise(rows, out_dir / "fig5_1_swap4.png", "swap4", 20),
        ),
        (
            "Fig. 5.2 style, swap2",
            lambda: figure_against_horizon(rows, out_dir / "fig5_2_swap2.png", "swap2"),
        ),
        (
            "Fig. 5.5 style, narrow_passage at N = 40",
            lambda: figure_against_noise(
                rows,
                out_dir / "fig5_5_narrow_passage.png",
                "narrow_passage",
                40,
                methods=SAMPLING_METHODS,
                figure="Fig. 5.5",
            ),
        ),
    ]
    written, skipped = [], []
    for name, make in specs:
        result = make()
        if result is None:
            skipped.append(name)
        else:
            written.append(result)
    return written, skipped


def _figure_section(figures: list[FigureFile], skipped: list[str], out_dir: Path) -> list[str]:
    """Section 3: the figures, linked relative to the report."""
    lines = ["## Box plots", ""]
    for f in figures:
        rel = f.path.relative_to(out_dir).as_posix()
        lines += [f"![{f.path.stem}]({rel})", "", f"*{f.caption}*", ""]
    if skipped:
        lines += [f"No reached trials, so no figure, for: {'; '.join(skipped)}.", ""]
    return lines


# --- findings --------------------------------------------------------------------------------


def _finding_sampled_path(cells: Cells) -> Finding:
    """Claim a (path): exponential sampling keeps paths almost as short as full sharing."""
    claim = "Sampled trajectory sharing (exp2) gives paths almost as short as full sharing"
    rule = (
        "holds if, in every (scenario, N) cell at noise 0 with reached trials of both exp2 and "
        f"full, exp2's mean path is at most {PATH_TOLERANCE:.0%} longer than full's "
        "(one-sided: the thesis claims 'almost as short as', so a shorter exp2 path agrees)"
    )
    compared: list[tuple[float, str, str]] = []
    for s, h, z in _pair_keys(cells, "exp2", "full", noises=(0,)):
        a = _mean(_cell(cells, s, "exp2", h, z).reached, "mean_path_length_m")
        b = _mean(_cell(cells, s, "full", h, z).reached, "mean_path_length_m")
        if a is not None and b is not None:
            compared.append((a / b - 1, _where(s, h), f"exp2 {a:.3f} m, full {b:.3f} m"))
    if not compared:
        return Finding("a1", claim, rule, NOT_ENOUGH, "no cell at noise 0 with both reached")
    excess, where, _ = max(compared)
    verdict = HOLDS if excess <= PATH_TOLERANCE else DOES_NOT_HOLD
    largest = max(abs(d) for d, _, _ in compared)
    summary = (
        f"worst of {len(compared)} cells: {where}, exp2 {excess:+.1%} against full; "
        f"largest difference either way {largest:.1%}"
    )
    evidence = tuple(f"{w}: {text} ({d:+.1%})" for d, w, text in compared)
    return Finding("a1", claim, rule, verdict, summary, evidence)


def _finding_sampled_time(cells: Cells) -> Finding:
    """Claim a (time): exponential sampling lowers the mean computation time."""
    claim = "Sampled trajectory sharing (exp2) needs less computation time than full sharing"
    rule = (
        "holds if exp2's mean computation time is lower than full's in every (scenario, N, "
        "noise) cell with completed trials of both"
    )
    compared: list[tuple[bool, str]] = []
    for s, h, z in _pair_keys(cells, "exp2", "full"):
        a = _mean(_cell(cells, s, "exp2", h, z).completed, "step_time_mean_ms")
        b = _mean(_cell(cells, s, "full", h, z).completed, "step_time_mean_ms")
        if a is not None and b is not None:
            compared.append((a < b, f"{_where(s, h, z)}: exp2 {a:.3f} ms, full {b:.3f} ms"))
    if not compared:
        return Finding("a2", claim, rule, NOT_ENOUGH, "no cell with completed trials of both")
    lower = sum(ok for ok, _ in compared)
    verdict = HOLDS if lower == len(compared) else DOES_NOT_HOLD
    summary = f"exp2 lower in {lower} of {len(compared)} cells"
    evidence = tuple(f"{text} ({'lower' if ok else 'not lower'})" for ok, text in compared)
    return Finding("a2", claim, rule, verdict, summary, evidence)


def _finding_variance(cells: Cells) -> Finding:
    """Claim b: exponential sampling gives less spread in path length under noise."""
    claim = "Under noise, sampled sharing (exp2) gives less variance in path length than full"
    rule = (
        "holds if the sample standard deviation of the mean path length of reached trials is "
        "lower for exp2 than for full in every (scenario, N) cell at noise 1 and 2 with at "
        "least two reached trials of each"
    )
    compared: list[tuple[bool, str]] = []
    for s, h, z in _pair_keys(cells, "exp2", "full", noises=(1, 2)):
        a = _sd(_cell(cells, s, "exp2", h, z).reached, "mean_path_length_m")
        b = _sd(_cell(cells, s, "full", h, z).reached, "mean_path_length_m")
        if a is not None and b is not None:
            compared.append((a < b, f"{_where(s, h, z)}: sd exp2 {a:.4f} m, full {b:.4f} m"))
    if not compared:
        return Finding("b", claim, rule, NOT_ENOUGH, "no noisy cell with two reached of each")
    lower = sum(ok for ok, _ in compared)
    verdict = HOLDS if lower == len(compared) else DOES_NOT_HOLD
    summary = f"exp2 sd lower in {lower} of {len(compared)} cells"
    evidence = tuple(f"{text} ({'lower' if ok else 'not lower'})" for ok, text in compared)
    return Finding("b", claim, rule, verdict, summary, evidence)


def _position_line(cells: Cells, s: str, h: int, z: int) -> tuple[bool, bool, str] | None:
    """Position sharing against trajectory sharing in one cell.

    Returns
    -------
    (position fell short, trajectory sharing always reached, success rates), or ``None``
    when position or every trajectory method has no completed trial there.
    """
    position = _cell(cells, s, "position", h, z)
    others = [(m, _cell(cells, s, m, h, z)) for m in TRAJECTORY_METHODS]
    others = [(m, c) for m, c in others if c.completed]
    if not position.completed or not others:
        return None
    deadlocks = position.total("deadlock")
    short = len(position.reached) < len(position.completed) or deadlocks > 0
    always = all(len(c.reached) == len(c.completed) for _, c in others)
    rates = ", ".join(f"{m} {c.success()}" for m, c in others)
    text = f"{_where(s, h, z)}: position {position.success()} (deadlocks: {deadlocks}), {rates}"
    return short, always, text


def _finding_position(cells: Cells) -> Finding:
    """Claim c: position sharing cannot guarantee reaching the goal; trajectory sharing can."""
    claim = "Position sharing fails to reach the goal where trajectory sharing reaches"
    rule = (
        "holds if in at least one (scenario, N, noise) cell position sharing reaches in fewer "
        "than all completed trials (or deadlocks) while every trajectory method run there "
        f"({', '.join(TRAJECTORY_METHODS)}) reaches in all of its completed trials"
    )
    keys = sorted(
        {k for m in TRAJECTORY_METHODS for k in _pair_keys(cells, "position", m)}, key=_key_order
    )
    compared = [line for k in keys if (line := _position_line(cells, *k)) is not None]
    if not compared:
        return Finding("c", claim, rule, NOT_ENOUGH, "no cell with position and trajectory runs")
    short = sum(s for s, _, _ in compared)
    decisive = sum(s and a for s, a, _ in compared)
    verdict = HOLDS if decisive else DOES_NOT_HOLD
    summary = (
        f"position below 100 % in {short} of {len(compared)} cells; in {decisive} of them "
        "trajectory sharing reached every time"
    )
    return Finding("c", claim, rule, verdict, summary, tuple(t for _, _, t in compared))


def _swap4_pairs(cells: Cells) -> dict[int, tuple[Cell, Cell]]:
    """Per noise level, the Table 5.5 MPC cell and the BVC cell, where both have trials."""
    table = thesis_numbers.TABLE_5_5
    scenario, horizon = table["scenario"], table["mpc"]["horizon"]
    levels = sorted({k[3] for k in cells if k[0] == scenario})
    pairs = {
        z: (_cell(cells, scenario, "exp2", horizon, z), _cell(cells, scenario, "bvc", 0, z))
        for z in levels
    }
    return {z: p for z, p in pairs.items() if p[0].trials and p[1].trials}


def _shorter_and_faster(z: int, mpc: Cell, bvc: Cell) -> tuple[bool, str] | None:
    """Whether MPC's mean path and travel time are both below BVC's at noise ``z``."""
    means = [
        _mean(c.reached, column)
        for column in ("mean_path_length_m", "travel_time_s")
        for c in (mpc, bvc)
    ]
    if any(v is None for v in means):
        return None
    path_mpc, path_bvc, time_mpc, time_bvc = means
    text = (
        f"noise {z}: path MPC {path_mpc:.3f} m, BVC {path_bvc:.3f} m; travel time MPC "
        f"{time_mpc:.1f} s, BVC {time_bvc:.1f} s; reached MPC {mpc.success()}, "
        f"BVC {bvc.success()}"
    )
    return path_mpc < path_bvc and time_mpc < time_bvc, text


def _finding_bvc_paths(cells: Cells, noisy: bool) -> Finding:
    """Claim d (paths): on swap4 MPC travels shorter and arrives sooner than BVC."""
    mpc = thesis_numbers.TABLE_5_5["mpc"]
    where = "at every noise level above 0" if noisy else "at noise 0"
    key = "d2" if noisy else "d1"
    claim = f"On swap4, MPC (exp2, N={mpc['horizon']}) is shorter and faster than BVC {where}"
    rule = (
        f"holds if, {where} with reached trials of both, MPC's mean path and mean traveling "
        "time (over reached trials) are both below BVC's"
    )
    pairs = _swap4_pairs(cells)
    levels = [z for z in pairs if (z > 0) == noisy]
    compared = [r for z in levels if (r := _shorter_and_faster(z, *pairs[z])) is not None]
    if not compared:
        return Finding(key, claim, rule, NOT_ENOUGH, f"no level {where} with both reached")
    better = sum(ok for ok, _ in compared)
    verdict = HOLDS if better == len(compared) else DOES_NOT_HOLD
    summary = f"MPC shorter and faster at {better} of {len(compared)} noise levels"
    return Finding(key, claim, rule, verdict, summary, tuple(t for _, t in compared))


def _finding_bvc_time(cells: Cells) -> Finding:
    """Claim d (computation): BVC needs less computation than MPC."""
    claim = "On swap4, BVC needs less computation time than MPC"
    rule = (
        "holds if BVC's mean computation time is below MPC's (exp2, Table 5.5's horizon) at "
        "every noise level with completed trials of both"
    )
    compared: list[tuple[bool, str]] = []
    for z, (mpc, bvc) in _swap4_pairs(cells).items():
        a = _mean(mpc.completed, "step_time_mean_ms")
        b = _mean(bvc.completed, "step_time_mean_ms")
        if a is not None and b is not None:
            compared.append((b < a, f"noise {z}: MPC {a:.3f} ms, BVC {b:.3f} ms"))
    if not compared:
        return Finding("d3", claim, rule, NOT_ENOUGH, "no noise level with both completed")
    cheaper = sum(ok for ok, _ in compared)
    verdict = HOLDS if cheaper == len(compared) else DOES_NOT_HOLD
    summary = f"BVC cheaper at {cheaper} of {len(compared)} noise levels"
    return Finding("d3", claim, rule, verdict, summary, tuple(t for _, t in compared))


def findings(rows: Iterable[Row]) -> list[Finding]:
    """The thesis's claims, each decided from the trials by its stated rule."""
    cells = group_cells(rows)
    return [
        _finding_sampled_path(cells),
        _finding_sampled_time(cells),
        _finding_variance(cells),
        _finding_position(cells),
        _finding_bvc_paths(cells, noisy=False),
        _finding_bvc_paths(cells, noisy=True),
        _finding_bvc_time(cells),
    ]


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


# --- overview --------------------------------------------------------------------------------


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

"""Box plots of a sweep in the style of the thesis's Figs. 5.1, 5.2 and 5.5 (one PNG each).

``figure_against_noise`` and ``figure_against_horizon`` draw one three-panel figure (path,
computation time, energy) from reached trials only and return it with its caption as a
:class:`FigureFile`, or ``None`` when no box has data.
"""

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
from matplotlib.patches import Patch

from sims.report_rows import (
    METHOD_LABELS,
    METHOD_ORDER,
    Cell,
    Cells,
    Row,
    _ordered,
    _values,
    group_cells,
)

SAMPLING_METHODS = ("full", "uniform3", "exp2", "exp3")
PANELS = (
    ("mean_path_length_m", "mean path length per robot (m)", "Traveled path"),
    ("step_time_mean_ms", "computation time (ms per robot-step)", "Computation time"),
    ("energy", "energy Σ uᵀRu", "Energy"),
)
_DPI = 110


@dataclass(frozen=True)
class FigureFile:
    """A figure written to disk and its caption."""

    path: Path
    caption: str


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

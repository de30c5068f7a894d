"""Figures of formation runs: graph generation, snapshots with the graph, edge lengths.

The formation counterparts of :mod:`sims.plots` (thesis Figs. 5.3 and 5.6):

- :func:`plot_graph_generation`: robot points, their Voronoi cells and the Delaunay
  formation edges (Fig. 5.6a);
- :func:`plot_formation_snapshots`: snapshot panels with the formation graph in force
  drawn as dashed lines (Figs. 5.3a,b and 5.6b,c);
- :func:`plot_edge_lengths`: every edge's length and desired length over time (Fig. 5.6d);
- :func:`plot_edge_length_band`: mean and min–max band over Monte Carlo runs (Fig. 5.3c).

An edge keeps its colour in every figure of a run: edges are numbered in order of first
appearance over the run's formation phases. Everything is written to a file with
matplotlib's headless Agg backend.
"""

import itertools
import math
import warnings
from collections.abc import Sequence

import matplotlib
import numpy as np

matplotlib.use("Agg")

import matplotlib.pyplot as plt
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch

from sims.metrics import edge_errors
from sims.plots import _draw_snapshot, _legend_handles, _panel_layout, _robot_colour
from sims.run_log import RunLog
from sqp_formation.formation_graph import voronoi

_DPI = 120
_VORONOI_MARGIN = 1.5  # m, around the points in plot_graph_generation
_EDGE_WIDTH = 1.6
_EDGE_DASHES = (0, (5, 3))
_REMOVED_FILL = "0.85"
_REMOVED_EDGE = "0.45"
_EVENT_COLOUR = "0.35"
_MAX_EDGE_LEGEND = 21  # more edges get one generic legend entry

Edge = tuple[int, int]


# ---------------------------------------------------------------------------------------
# Edge bookkeeping
# ---------------------------------------------------------------------------------------


def _edge_colour(k: int, total: int) -> tuple[float, float, float, float]:
    """RGBA colour of edge number ``k`` of ``total``.

    tab10 up to 10 edges; beyond, tab20's ten dark shades first, then its light ones
    (cycling), so that the first ten edges keep distinct hues.
    """
    if total <= 10:
        return matplotlib.colormaps["tab10"](k % 10)
    k %= 20
    return matplotlib.colormaps["tab20"](2 * k if k < 10 else 2 * (k - 10) + 1)


def _edge_label(edge: Edge) -> str:
    return f"{edge[0]}–{edge[1]}"


def _as_key(a: int, b: int) -> Edge:
    return (min(int(a), int(b)), max(int(a), int(b)))


def _edge_keys(log: RunLog) -> list[Edge]:
    """Every edge (i, j), i < j, of the run's formation phases, in order of first appearance."""
    keys: dict[Edge, None] = {}
    for phase in log.formation:
        for a, b in np.asarray(phase.edges, dtype=int).reshape(-1, 2).tolist():
            keys.setdefault(_as_key(a, b), None)
    return list(keys)


def _phase_index(log: RunLog, t: float) -> int:
    """Index of the formation phase in force at time ``t`` (s); -1 before the first one."""
    starts = np.array([p.start for p in log.formation], dtype=float)
    return int(np.searchsorted(starts, t + 1e-9, side="right") - 1)


def _edge_series(log: RunLog, keys: Sequence[Edge]) -> tuple[np.ndarray, np.ndarray]:
    """Length and desired length of each edge in ``keys`` over the run.

    Returns
    -------
    lengths : (T+1, K) actual length (m) of edge ``keys[k]``, NaN while it is not in force
    desired : (T+1, K) its desired length (m), NaN likewise
    """
    T1 = np.asarray(log.times).size
    lengths = np.full((T1, len(keys)), np.nan)
    desired = np.full((T1, len(keys)), np.nan)
    if not log.formation:
        return lengths, desired
    column = {key: k for k, key in enumerate(keys)}
    actual, wanted, phase = edge_errors(log)
    for f, p in enumerate(log.formation):
        rows = np.flatnonzero(phase == f)
        for e, (a, b) in enumerate(np.asarray(p.edges, dtype=int).reshape(-1, 2).tolist()):
            k = column.get(_as_key(a, b))
            if k is not None:
                lengths[rows, k] = actual[rows, e]
                desired[rows, k] = wanted[rows, e]
    return lengths, desired


def _event_label(log: RunLog, start: float) -> str:
    """What happened at the phase change at ``start`` (s): removed robots or a new shape."""
    if log.active is None:
        return "event"
    times = np.asarray(log.times, dtype=float)
    k = int(np.argmin(np.abs(times - start)))
    before = log.active[max(k - 1, 0)]
    removed = np.flatnonzero(before & ~log.active[k]).tolist()
    if removed:
        return "robot " + ", ".join(map(str, removed)) + " removed"
    return "new formation"


def _draw_events(ax: Axes, log: RunLog) -> bool:
    """Vertical lines (with a label) at the run's phase changes; True if there were any."""
    drawn = False
    for phase in log.formation[1:]:
        ax.axvline(phase.start, color=_EVENT_COLOUR, linestyle="-.", linewidth=1.0, zorder=1)
        ax.annotate(
            _event_label(log, phase.start),
            xy=(phase.start, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(3, -3),
            textcoords="offset points",
            ha="left",
            va="top",
            fontsize=7,
            color=_EVENT_COLOUR,
        )
        drawn = True
    return drawn


def _time_lengths_legend(ax: Axes, handles: list[Artist]) -> None:
    """Legend outside the axes on the right (edge lists can be long)."""
    ncol = 1 if len(handles) <= 14 else 2
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, ncol=ncol)


# ---------------------------------------------------------------------------------------
# Graph generation (Fig. 5.6a)
# ---------------------------------------------------------------------------------------


def _voronoi_segments(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """Voronoi ridges of ``points`` as finite segments, (S, 2, 2) in m.

    Unbounded ridges are extended outwards from their finite vertex until they have left
    the plotted box [lo, hi] (the axes clip them there), even from a vertex far outside it.
    None if there is no diagram (fewer than 3 points, collinear points).
    """
    vor = voronoi(points)
    if vor is None:
        return None
    centre = points.mean(axis=0)
    box_centre, diagonal = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo))
    segments = []
    for pair, ridge in zip(vor.ridge_points, vor.ridge_vertices, strict=True):
        ridge = np.asarray(ridge)
        if np.all(ridge >= 0):
            segments.append(vor.vertices[ridge])
            continue
        finite = ridge[ridge >= 0]
        if finite.size == 0:  # a line between two points only; not in a 2-D diagram
            continue
        start = vor.vertices[finite[0]]
        tangent = points[pair[1]] - points[pair[0]]
        tangent = tangent / np.linalg.norm(tangent)
        normal = np.array([-tangent[1], tangent[0]])
        midpoint = points[pair].mean(axis=0)
        side = np.sign(np.dot(midpoint - centre, normal)) or np.sign(np.dot(start - centre, normal))
        direction = (side or 1.0) * normal
        reach = diagonal + float(np.linalg.norm(start - box_centre))
        segments.append(np.stack([start, start + reach * direction]))
    return np.array(segments, dtype=float).reshape(-1, 2, 2)


def plot_graph_generation(
    positions: np.ndarray, edges: np.ndarray, path: str, title: str = ""
) -> None:
    """Save the construction of a formation graph (thesis Fig. 5.6a).

    The robots' points with their ids, the Voronoi diagram of the points (solid black lines,
    clipped to the points' bounding box plus a 1.5 m margin) and the formation edges (the
    Delaunay graph, dashed, one colour per edge, legend "i–j: length"). Two robots or
    collinear points have no Voronoi diagram drawn, only the edges.

    Parameters
    ----------
    positions : (M, 2) robot positions (m); robot i is row i
    edges : (E, 2) robot ids of each edge, e.g. ``delaunay_graph(positions).edges``; may be
        empty (0, 2)
    path : output image file (format from the extension)
    title : figure title; none by default

    Raises
    ------
    ValueError
        ``positions`` is not (M, 2) finite, or ``edges`` not (E, 2) ids of those robots.
    """
    points = np.asarray(positions, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or not points.size:
        raise ValueError(f"positions: expected an (M, 2) array, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("positions: values must be finite")
    pairs = np.asarray(edges)
    if pairs.size == 0:
        pairs = np.empty((0, 2), dtype=int)
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise ValueError(f"edges: expected an (E, 2) array, got shape {pairs.shape}")
    pairs = pairs.astype(int)
    if pairs.size and (pairs.min() < 0 or pairs.max() >= len(points)):
        raise ValueError(f"edges: robot ids must be in [0, {len(points)})")

    lo = points.min(axis=0) - _VORONOI_MARGIN
    hi = points.max(axis=0) + _VORONOI_MARGIN
    segments = _voronoi_segments(points, lo, hi)

    width, height = hi - lo
    fig_w = 6.0
    fig_h = float(np.clip(fig_w * height / width, 3.0, 8.0)) + 0.6
    fig, ax = plt.subplots(figsize=(fig_w + 1.6, fig_h))
    try:
        handles: list[Artist] = [
            Line2D([], [], color="black", marker="o", linestyle="none", label="robot"),
        ]
        if segments is not None:
            ax.add_collection(LineCollection(segments, colors="black", linewidths=1.2, zorder=2))
            handles.append(Line2D([], [], color="black", linewidth=1.2, label="Voronoi diagram"))
        for k, (a, b) in enumerate(pairs.tolist()):
            colour = _edge_colour(k, len(pairs))
            length = float(np.linalg.norm(points[b] - points[a]))
            (line,) = ax.plot(
                points[[a, b], 0],
                points[[a, b], 1],
                color=colour,
                linestyle=_EDGE_DASHES,
                linewidth=_EDGE_WIDTH,
                zorder=3,
                label=f"{_edge_label(_as_key(a, b))}: {length:.2f} m",
            )
            if len(pairs) <= _MAX_EDGE_LEGEND:
                handles.append(line)
        if len(pairs) > _MAX_EDGE_LEGEND:
            handles.append(
                Line2D([], [], color="0.3", linestyle=_EDGE_DASHES, label="formation edge")
            )
        for m, p in enumerate(points):
            ax.plot(p[0], p[1], "o", color=_robot_colour(m), mec="black", ms=8, zorder=4)
            ax.annotate(
                str(m),
                xy=(float(p[0]), float(p[1])),
                xytext=(6, 6),
                textcoords="offset points",
                fontsize=10,
                fontweight="bold",
                zorder=5,
            )
        ax.set_xlim(float(lo[0]), float(hi[0]))
        ax.set_ylim(float(lo[1]), float(hi[1]))
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(True, linewidth=0.3, alpha=0.5)
        if title:
            ax.set_title(title)
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=_DPI, bbox_inches="tight", pad_inches=0.1)
    finally:
        plt.close(fig)


# ---------------------------------------------------------------------------------------
# Snapshots with the formation graph (Figs. 5.3a,b, 5.6b,c)
# ---------------------------------------------------------------------------------------


def _snapshot_indices(log: RunLog, panels: int, times: Sequence[float] | None) -> list[int]:
    """Indices into ``log.times`` of the panels (as ``sims.plots.plot_snapshots``)."""
    n_states = log.states.shape[0]
    if times is None:
        if panels < 1:
            raise ValueError(f"panels must be >= 1, got {panels}")
        start = 0 if panels > 1 else n_states - 1
        return [int(i) for i in np.rint(np.linspace(start, n_states - 1, panels))]
    recorded = np.asarray(log.times, dtype=float)
    indices = [int(np.argmin(np.abs(recorded - t))) for t in times]
    if not indices:
        raise ValueError("times must not be empty")
    return indices


def _draw_formation(ax: Axes, log: RunLog, index: int, colours: dict[Edge, object]) -> None:
    """Dashed formation edges in force at ``index`` and robot ids; grey out removed robots."""
    pos = np.asarray(log.states, dtype=float)[index, :, :2]
    active = np.ones(log.n_robots, dtype=bool) if log.active is None else log.active[index]
    f = _phase_index(log, float(log.times[index])) if log.formation else -1
    if f >= 0:
        for a, b in np.asarray(log.formation[f].edges, dtype=int).reshape(-1, 2).tolist():
            if not (active[a] and active[b]):
                continue
            ax.plot(
                pos[[a, b], 0],
                pos[[a, b], 1],
                color=colours[_as_key(a, b)],
                linestyle=_EDGE_DASHES,
                linewidth=_EDGE_WIDTH,
                zorder=4.5,
            )
    for m in range(log.n_robots):
        p = (float(pos[m, 0]), float(pos[m, 1]))
        if not active[m]:  # cover the robot drawn by _draw_snapshot
            ax.add_patch(
                Circle(
                    p,
                    log.safety_radius,
                    facecolor=_REMOVED_FILL,
                    edgecolor=_REMOVED_EDGE,
                    linewidth=0.8,
                    zorder=7,
                )
            )
            ax.plot(p[0], p[1], marker="x", color=_REMOVED_EDGE, linestyle="none", zorder=8)
        ax.annotate(
            str(m) if active[m] else f"{m} (removed)",
            xy=p,
            xytext=(6, 6),
            textcoords="offset points",
            fontsize=9,
            fontweight="bold",
            color="black" if active[m] else _REMOVED_EDGE,
            zorder=9,
            annotation_clip=False,
        )


def plot_formation_snapshots(
    log: RunLog, path: str, panels: int = 4, times: Sequence[float] | None = None
) -> None:
    """Save snapshot panels of a formation run (thesis Figs. 5.3a,b and 5.6b,c).

    Each panel is a :func:`sims.plots.plot_snapshots` panel (trails, bodies, safety circles,
    MPC plans, goals, obstacles) plus the formation graph in force at that time: its edges
    as dashed lines between the robots, one colour per edge, the same in every panel (and
    in :func:`plot_edge_lengths`). Robots are labelled with their ids; a robot removed from
    the run (``log.active``) is greyed out and its edges are not drawn.

    Parameters
    ----------
    log : the run
    path : output image file (format from the extension)
    panels : number of panels when ``times`` is None, evenly spaced from the first to the
        final recorded time
    times : snapshot times (s), each mapped to the nearest recorded time
    """
    indices = _snapshot_indices(log, panels, times)
    keys = _edge_keys(log)
    colours = {key: _edge_colour(k, len(keys)) for k, key in enumerate(keys)}

    n = len(indices)
    nrows, ncols, panel_w, panel_h, limits = _panel_layout(log, n)
    base = _legend_handles(log)
    edge_handles: list[Artist] = []
    if len(keys) <= _MAX_EDGE_LEGEND:
        edge_handles = [
            Line2D([], [], color=colours[key], linestyle=_EDGE_DASHES, label=_edge_label(key))
            for key in keys
        ]
    elif keys:
        edge_handles = [Line2D([], [], color="0.3", linestyle=_EDGE_DASHES, label="formation edge")]
    shown_active = (
        np.ones((n, log.n_robots), dtype=bool) if log.active is None else log.active[indices]
    )
    if not shown_active.all():
        base.append(Patch(facecolor=_REMOVED_FILL, edgecolor=_REMOVED_EDGE, label="removed"))
    # legends below the panels: the snapshot elements, then the edges (each row ~0.22 in)
    base_cols = min(len(base), 5 * ncols)
    base_h = 0.22 * math.ceil(len(base) / base_cols) + 0.1  # in
    edge_cols = max(1, min(len(edge_handles), 6 * ncols))
    edge_h = 0.22 * (math.ceil(len(edge_handles) / edge_cols) + 1) if edge_handles else 0.0
    fig_h = panel_h * nrows + 0.3 + base_h + edge_h
    fig, axes = plt.subplots(nrows, ncols, figsize=(panel_w * ncols, fig_h), squeeze=False)
    try:
        flat = axes.ravel()
        for ax, index in zip(flat, indices, strict=False):
            _draw_snapshot(ax, log, index, limits)
            _draw_formation(ax, log, index, colours)
        for ax in flat[n:]:
            ax.set_visible(False)
        fig.legend(
            handles=base,
            loc="lower center",
            bbox_to_anchor=(0.5, 0.0),
            ncol=base_cols,
            fontsize=8,
            frameon=False,
        )
        if edge_handles:
            fig.legend(
                handles=edge_handles,
                loc="lower center",
                bbox_to_anchor=(0.5, base_h / fig_h),
                ncol=edge_cols,
                fontsize=8,
                frameon=False,
                title="formation edges (dashed)",
                title_fontsize=8,
                borderaxespad=0.0,
            )
        fig.tight_layout(rect=(0.0, (base_h + edge_h) / fig_h, 1.0, 1.0))
        fig.savefig(path, dpi=_DPI, bbox_inches="tight", pad_inches=0.1)
    finally:
        plt.close(fig)


# ---------------------------------------------------------------------------------------
# Edge lengths over time (Figs. 5.3c, 5.6d)
# ---------------------------------------------------------------------------------------


def _finish_time_axes(ax: Axes, t: np.ndarray) -> None:
    ax.set_xlabel("time (s)")
    ax.set_ylabel("edge length (m)")
    if t[-1] > t[0]:
        ax.set_xlim(float(t[0]), float(t[-1]))
    ax.set_ylim(bottom=0.0)
    ax.grid(True, linewidth=0.3, alpha=0.5)


def _draw_desired(ax: Axes, t: np.ndarray, desired: np.ndarray, colours: Sequence) -> None:
    """Desired lengths as dotted lines, one colour per edge.

    Edges that want the same length at the same time would hide each other's dots, so
    within every stretch of time where the desired lengths do not change, edges sharing a
    value get interleaved dots (each colour in turn).

    Parameters
    ----------
    t : (T,) times (s)
    desired : (T, K) desired length of each edge (m), NaN while it is not in force
    colours : K colours
    """
    T = desired.shape[0]
    key = np.where(np.isnan(desired), -1.0, np.round(desired, 6))  # (T, K)
    changes = np.flatnonzero(np.any(key[1:] != key[:-1], axis=1)) + 1
    bounds = [0, *changes.tolist(), T]
    for s, e in itertools.pairwise(bounds):
        end = t[min(e, T - 1)]  # a stretch runs up to the next one's start
        groups: dict[float, list[int]] = {}
        for k in np.flatnonzero(~np.isnan(desired[s])).tolist():
            groups.setdefault(float(key[s, k]), []).append(k)
        for value, members in groups.items():
            g = len(members)
            for pos, k in enumerate(members):
                ax.plot(
                    [t[s], end],
                    [value, value],
                    color=colours[k],
                    linestyle=(1.5 * pos, (1.5, 1.5 * (2 * g - 1))),
                    linewidth=1.4,
                    zorder=2,
                )


def _legend_extras(events: bool) -> list[Artist]:
    extras: list[Artist] = [Line2D([], [], color="0.3", linestyle=":", label="desired")]
    if events:
        extras.append(Line2D([], [], color=_EVENT_COLOUR, linestyle="-.", label="event"))
    return extras


def plot_edge_lengths(log: RunLog, path: str) -> None:
    """Save every formation edge's length over time (thesis Figs. 5.3c, 5.6d).

    One solid line per edge (i, j), labelled "i–j", while the edge is in force, and its
    desired length d̄_ij as a dotted line of the same colour; edge colours are those of
    :func:`plot_formation_snapshots`. Phase changes (reshape or removal events) are marked by
    vertical dash-dotted lines, labelled with what happened.

    Parameters
    ----------
    log : the run
    path : output image file (format from the extension)

    Raises
    ------
    ValueError
        The run has no formation graph (``log.formation`` is empty).
    """
    if not log.formation:
        raise ValueError(f"run {log.name!r} has no formation graph")
    t = np.asarray(log.times, dtype=float)
    keys = _edge_keys(log)
    lengths, desired = _edge_series(log, keys)
    fig, ax = plt.subplots(figsize=(8.5, 4.2))
    try:
        colours = [_edge_colour(k, len(keys)) for k in range(len(keys))]
        handles: list[Artist] = []
        for k, key in enumerate(keys):
            (line,) = ax.plot(
                t, lengths[:, k], color=colours[k], linewidth=1.4, label=_edge_label(key), zorder=3
            )
            handles.append(line)
        _draw_desired(ax, t, desired, colours)
        events = _draw_events(ax, log)
        _finish_time_axes(ax, t)
        ax.set_title(f"{log.name}: formation edge lengths")
        _time_lengths_legend(ax, handles + _legend_extras(events))
        fig.tight_layout()
        fig.savefig(path, dpi=_DPI, bbox_inches="tight", pad_inches=0.1)
    finally:
        plt.close(fig)


def plot_edge_length_band(logs: Sequence[RunLog], path: str) -> None:
    """Save the edge lengths over Monte Carlo runs: mean and min–max band (thesis Fig. 5.3c).

    For each edge of the first run's first formation phase: the mean over the runs (solid),
    the range from the minimum to the maximum over the runs (shaded) and the mean desired
    length (dotted), in one colour per edge. Runs of different lengths are padded with their
    final values; times where an edge is not in force in a run (after an event) are left out
    of that run's statistics. Phase changes of the first run are marked as in
    :func:`plot_edge_lengths`.

    Parameters
    ----------
    logs : runs of one scenario with different seeds, all with a formation graph
    path : output image file (format from the extension)

    Raises
    ------
    ValueError
        ``logs`` is empty or the first run has no formation graph.
    """
    if not logs:
        raise ValueError("logs must not be empty")
    first = logs[0]
    if not first.formation:
        raise ValueError(f"run {first.name!r} has no formation graph")
    keys = [
        _as_key(a, b) for a, b in np.asarray(first.formation[0].edges, int).reshape(-1, 2).tolist()
    ]
    series = [_edge_series(log, keys) for log in logs]
    T1 = max(s[0].shape[0] for s in series)

    def padded(k: int) -> np.ndarray:  # (runs, T1, K)
        return np.stack([np.pad(s[k], ((0, T1 - s[k].shape[0]), (0, 0)), "edge") for s in series])

    lengths, desired = padded(0), padded(1)
    longest = max(logs, key=lambda log: np.asarray(log.times).size)
    t = np.asarray(longest.times, dtype=float)
    with warnings.catch_warnings():  # all-NaN where an edge is in force in no run
        warnings.simplefilter("ignore", RuntimeWarning)
        mean, low, high = (f(lengths, axis=0) for f in (np.nanmean, np.nanmin, np.nanmax))
        goal = np.nanmean(desired, axis=0)

    fig, ax = plt.subplots(figsize=(8.5, 4.2))
    try:
        colours = [_edge_colour(k, len(keys)) for k in range(len(keys))]
        handles: list[Artist] = []
        for k, key in enumerate(keys):
            ax.fill_between(t, low[:, k], high[:, k], color=colours[k], alpha=0.25, linewidth=0)
            (line,) = ax.plot(
                t, mean[:, k], color=colours[k], linewidth=1.4, label=_edge_label(key), zorder=3
            )
            handles.append(line)
        _draw_desired(ax, t, goal, colours)
        events = _draw_events(ax, first)
        _finish_time_axes(ax, t)
        levels = sorted({int(log.noise_level) for log in logs})
        noise = ", ".join(map(str, levels))
        plural = "s" if len(levels) > 1 else ""
        ax.set_title(
            f"{first.name}: edge lengths over {len(logs)} run{'s' if len(logs) != 1 else ''}, "
            f"noise level{plural} {noise}"
        )
        extras = [
            Line2D([], [], color="0.3", linewidth=1.4, label="mean over runs"),
            Patch(facecolor="0.3", alpha=0.25, label="min–max over runs"),
            *_legend_extras(events),
        ]
        _time_lengths_legend(ax, handles + extras)
        fig.tight_layout()
        fig.savefig(path, dpi=_DPI, bbox_inches="tight", pad_inches=0.1)
    finally:
        plt.close(fig)

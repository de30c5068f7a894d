"""Figures of a closed-loop run: snapshot panels, distance histories and an animated GIF.

All functions take a :class:`~sims.run_log.RunLog` and write a file; nothing is shown on screen
(the module selects matplotlib's headless Agg backend).
"""

import itertools
import math
from collections.abc import Sequence

import matplotlib
import numpy as np

matplotlib.use("Agg")

import matplotlib.pyplot as plt
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch

from sims.metrics import nearest_distances
from sims.run_log import RunLog

_MARGIN = 0.7  # m, added around the data extents
_DPI = 120
_OBSTACLE_FILL = "0.6"
_INFLATED_COLOUR = "tab:red"
_PLAN_COLOUR = "tab:green"
_TRAIL_COLOUR = "black"
_MAX_PAIR_LABELS = 10

Limits = tuple[tuple[float, float], tuple[float, float]]


def _robot_colour(m: int) -> tuple[float, float, float, float]:
    """RGBA colour of robot ``m`` (tab10, cycling)."""
    return matplotlib.colormaps["tab10"](m % 10)


def _axis_limits(log: RunLog) -> Limits:
    """Fixed axis limits covering every state, goal and obstacle of the run, plus a margin.

    Returns
    -------
    ((xmin, xmax), (ymin, ymax)) in m, with ``_MARGIN`` added on every side.
    """
    points = [log.states[..., :2].reshape(-1, 2), log.goals[:, :2]]
    lo = np.min(np.concatenate(points), axis=0)
    hi = np.max(np.concatenate(points), axis=0)
    radii = np.asarray(log.obstacle_radii, dtype=float)
    if radii.size:
        centres = np.asarray(log.obstacle_centres, dtype=float)  # (T+1, K, 2)
        lo = np.minimum(lo, np.min(centres - radii[None, :, None], axis=(0, 1)))
        hi = np.maximum(hi, np.max(centres + radii[None, :, None], axis=(0, 1)))
    return (
        (float(lo[0] - _MARGIN), float(hi[0] + _MARGIN)),
        (float(lo[1] - _MARGIN), float(hi[1] + _MARGIN)),
    )


def _arrow(ax: Axes, start: np.ndarray, angle: float, length: float, colour: object) -> None:
    """Draw a heading arrow of ``length`` (m) from ``start`` (2,) at ``angle`` (rad)."""
    end = start + length * np.array([math.cos(angle), math.sin(angle)])
    ax.annotate(
        "",
        xy=(float(end[0]), float(end[1])),
        xytext=(float(start[0]), float(start[1])),
        arrowprops={
            "arrowstyle": "-|>",
            "color": colour,
            "lw": 1.5,
            "shrinkA": 0,
            "shrinkB": 0,
            "mutation_scale": 12,
        },
        annotation_clip=False,
        zorder=6,
    )


def _draw_snapshot(ax: Axes, log: RunLog, index: int, limits: Limits) -> None:
    """Draw the run at recorded state ``index`` into ``ax`` (which should be empty).

    Parameters
    ----------
    ax : target axes
    log : the run
    index : index into ``log.times`` / ``log.states``, 0 <= index <= T
    limits : fixed axis limits ((xmin, xmax), (ymin, ymax)) in m
    """
    n_steps = log.plans.shape[0]
    nx = log.states.shape[2]
    span = max(limits[0][1] - limits[0][0], limits[1][1] - limits[1][0])
    arrow_length = log.safety_radius + 0.04 * span  # pokes out of the safety circle

    radii = np.asarray(log.obstacle_radii, dtype=float)
    for centre, radius in zip(log.obstacle_centres[index], radii, strict=True):
        c = (float(centre[0]), float(centre[1]))
        ax.add_patch(Circle(c, radius, facecolor=_OBSTACLE_FILL, edgecolor="0.35", zorder=1))
        ax.add_patch(
            Circle(
                c,
                radius + log.safety_radius,
                fill=False,
                edgecolor=_INFLATED_COLOUR,
                linestyle="--",
                linewidth=1.0,
                zorder=1,
            )
        )

    plan_step = min(index, n_steps - 1)
    for m in range(log.n_robots):
        colour = _robot_colour(m)
        goal = log.goals[m]
        ax.plot(
            goal[0],
            goal[1],
            marker="*",
            markersize=11,
            color=colour,
            mec="black",
            mew=0.6,
            linestyle="none",
            zorder=4,
        )
        if nx == 3:
            _arrow(ax, goal[:2], float(goal[2]), 0.8 * arrow_length, colour)

        trail = log.states[: index + 1, m, :2]
        ax.plot(trail[:, 0], trail[:, 1], color=_TRAIL_COLOUR, linewidth=1.2, zorder=3)

        if n_steps > 0:
            plan = log.plans[plan_step, m, :, :2]
            ax.plot(
                plan[:, 0],
                plan[:, 1],
                linestyle="none",
                marker="x",
                markersize=4,
                markeredgewidth=0.9,
                color=_PLAN_COLOUR,
                zorder=4,
            )
            if _shows_sharing(log):
                shared = plan[log.shared_indices]
                ax.plot(
                    shared[:, 0],
                    shared[:, 1],
                    linestyle="none",
                    marker="o",
                    markersize=6,
                    markerfacecolor="none",
                    markeredgecolor=colour,
                    markeredgewidth=1.1,
                    zorder=4,
                )

        state = log.states[index, m]
        p = (float(state[0]), float(state[1]))
        ax.add_patch(
            Circle(
                p,
                log.robot_radius,
                facecolor=colour,
                edgecolor="black",
                linewidth=0.6,
                alpha=0.8,
                zorder=5,
            )
        )
        ax.plot(p[0], p[1], marker="+", markersize=6, color="black", linestyle="none", zorder=6)
        ax.add_patch(
            Circle(
                p,
                log.safety_radius,
                fill=False,
                edgecolor=colour,
                linestyle="--",
                linewidth=1.0,
                zorder=5,
            )
        )
        if nx == 3:
            _arrow(ax, state[:2], float(state[2]), arrow_length, colour)

    ax.set_xlim(*limits[0])
    ax.set_ylim(*limits[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"t = {float(log.times[index]):.1f} s")
    ax.grid(True, linewidth=0.3, alpha=0.5)


def _shows_sharing(log: RunLog) -> bool:
    """Mark the shared samples (thesis Figs. 4.7, 4.8) when several robots share plans."""
    return log.n_robots > 1 and log.shared_indices is not None


def _legend_handles(log: RunLog) -> list[Artist]:
    """Proxy artists explaining the elements drawn by :func:`_draw_snapshot`."""
    colour = _robot_colour(0)
    handles: list[Artist] = [
        Line2D([], [], color=_TRAIL_COLOUR, linewidth=1.2, label="trail"),
        Line2D([], [], color=colour, marker="o", linestyle="none", mec="black", label="robot"),
        Line2D([], [], color=colour, linestyle="--", label="safety radius"),
        Line2D([], [], color=_PLAN_COLOUR, marker="x", linestyle="none", label="MPC plan"),
        Line2D(
            [],
            [],
            color=colour,
            marker="*",
            markersize=10,
            mec="black",
            linestyle="none",
            label="goal",
        ),
    ]
    if _shows_sharing(log):
        handles.append(
            Line2D(
                [],
                [],
                marker="o",
                markerfacecolor="none",
                markeredgecolor=colour,
                linestyle="none",
                label="shared sample",
            )
        )
    if np.asarray(log.obstacle_radii).size:
        handles += [
            Patch(facecolor=_OBSTACLE_FILL, edgecolor="0.35", label="obstacle"),
            Line2D([], [], color=_INFLATED_COLOUR, linestyle="--", label="obstacle + r_safety"),
        ]
    return handles


def _panel_layout(log: RunLog, n: int):
    """Grid of ``n`` snapshot panels: rows, columns, panel width and height (in), limits."""
    ncols = math.ceil(math.sqrt(n))
    nrows = math.ceil(n / ncols)
    limits = _axis_limits(log)
    width = limits[0][1] - limits[0][0]
    height = limits[1][1] - limits[1][0]
    panel_w = 4.5
    panel_h = float(np.clip(panel_w * height / width, 1.5, 7.0)) + 0.9
    return nrows, ncols, panel_w, panel_h, limits


def _nearest_indices(log: RunLog, times: Sequence[float]) -> list[int]:
    """Indices into ``log.times`` (T+1,) nearest to each of ``times`` (s)."""
    recorded = np.asarray(log.times, dtype=float)
    return [int(np.argmin(np.abs(recorded - t))) for t in times]


def plot_snapshots(
    log: RunLog, path: str, times: Sequence[float] | None = None, panels: int = 4
) -> None:
    """Save a grid of snapshot panels of the run.

    Each panel shows, at one recorded time, every robot's trail so far, its body (radius
    ``robot_radius``), safety circle (``safety_radius``, dashed), current MPC plan (green x),
    heading (nx == 3) and goal, plus the obstacles and their inflated (+ r_safety) circles.

    Parameters
    ----------
    log : the run
    path : output image file (format from the extension)
    times : snapshot times (s), each mapped to the nearest recorded time; default ``panels``
        times evenly spaced from the first to the final recorded time
    panels : number of panels when ``times`` is None
    """
    n_states = log.states.shape[0]
    if times is None:
        if panels < 1:
            raise ValueError(f"panels must be >= 1, got {panels}")
        start = 0 if panels > 1 else n_states - 1
        indices = [int(i) for i in np.rint(np.linspace(start, n_states - 1, panels))]
    else:
        indices = _nearest_indices(log, times)
        if not indices:
            raise ValueError("times must not be empty")

    n = len(indices)
    nrows, ncols, panel_w, panel_h, limits = _panel_layout(log, n)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(panel_w * ncols, panel_h * nrows + 0.6), squeeze=False
    )
    try:
        flat = axes.ravel()
        for ax, index in zip(flat, indices, strict=False):
            _draw_snapshot(ax, log, index, limits)
        for ax in flat[n:]:
            ax.set_visible(False)
        handles = _legend_handles(log)
        fig.legend(
            handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False
        )
        fig.tight_layout(rect=(0.0, 0.05, 1.0, 1.0))
        fig.savefig(path, dpi=_DPI)
    finally:
        plt.close(fig)


def plot_distance(log: RunLog, path: str) -> None:
    """Save distance histories of the run.

    For M >= 2: centre distance (m) of every robot pair over time, with lines at
    2 r_safety and 2 r_robot (collision). For M == 1: distance to the goal and clearance to
    the nearest obstacle (centre distance - obstacle radius - r_robot) over time, with a line
    at r_safety - r_robot.

    Parameters
    ----------
    log : the run
    path : output image file
    """
    t = np.asarray(log.times, dtype=float)  # (T+1,)
    pos = np.asarray(log.states, dtype=float)[..., :2]  # (T+1, M, 2)
    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    try:
        if log.n_robots >= 2:
            pairs = list(itertools.combinations(range(log.n_robots), 2))
            dists = np.stack([np.linalg.norm(pos[:, a] - pos[:, b], axis=1) for a, b in pairs])
            if len(pairs) <= _MAX_PAIR_LABELS:
                for (a, b), d in zip(pairs, dists, strict=True):
                    ax.plot(t, d, linewidth=1.2, label=f"robots {a}-{b}")
            else:
                for d in dists:
                    ax.plot(t, d, color="0.75", linewidth=0.6)
                ax.plot(
                    t,
                    dists.min(axis=0),
                    color="black",
                    linewidth=1.4,
                    label=f"minimum over {len(pairs)} pairs",
                )
            ax.axhline(
                2 * log.safety_radius, color="tab:orange", linestyle="--", label="2 r_safety"
            )
            ax.axhline(2 * log.robot_radius, color="tab:red", linestyle="-", label="collision")
            ax.set_ylabel("pairwise centre distance (m)")
        else:
            goal_dist = np.linalg.norm(pos[:, 0] - log.goals[0, :2], axis=1)
            ax.plot(t, goal_dist, color="tab:blue", linewidth=1.4, label="distance to goal")
            radii = np.asarray(log.obstacle_radii, dtype=float)
            if radii.size:
                centres = np.asarray(log.obstacle_centres, dtype=float)  # (T+1, K, 2)
                centre_dist = np.linalg.norm(centres - pos[:, :1], axis=2)  # (T+1, K)
                clearance = np.min(centre_dist - radii[None, :], axis=1) - log.robot_radius
                ax.plot(
                    t,
                    clearance,
                    color="tab:green",
                    linewidth=1.4,
                    label="clearance to nearest obstacle",
                )
                ax.axhline(
                    log.safety_radius - log.robot_radius,
                    color="tab:orange",
                    linestyle="--",
                    label="r_safety - r_robot",
                )
                ax.axhline(0.0, color="tab:red", linestyle="-", linewidth=0.8, label="collision")
            ax.set_ylabel("distance (m)")
        ax.set_xlabel("time (s)")
        if t[-1] > t[0]:
            ax.set_xlim(t[0], t[-1])
        ax.set_ylim(bottom=min(0.0, ax.get_ylim()[0]))
        ax.grid(True, linewidth=0.3, alpha=0.5)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(path, dpi=_DPI)
    finally:
        plt.close(fig)


def animate(log: RunLog, path: str, fps: int = 10, max_frames: int = 150) -> None:
    """Save an animated GIF of the run, one snapshot panel per frame.

    Parameters
    ----------
    log : the run
    path : output ``.gif`` file
    fps : frames per second
    max_frames : at most this many frames; recorded states are subsampled evenly (the first
        and final states are always included)
    """
    if max_frames < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    n_states = log.states.shape[0]
    count = min(max_frames, n_states)
    frames = np.unique(np.rint(np.linspace(0, n_states - 1, count)).astype(int))
    limits = _axis_limits(log)
    width = limits[0][1] - limits[0][0]
    height = limits[1][1] - limits[1][0]
    axes_w = 5.5  # in, plus room on the right for the legend
    axes_h = float(np.clip(axes_w * height / width, 2.5, 8.0))
    fig, ax = plt.subplots(figsize=(axes_w + 2.0, axes_h + 0.9))
    try:
        handles = _legend_handles(log)

        def update(index: int) -> list[Artist]:
            ax.clear()
            _draw_snapshot(ax, log, int(index), limits)
            ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7)
            return []

        update(int(frames[0]))  # so that the layout accounts for labels and legend
        fig.tight_layout()
        anim = FuncAnimation(fig, update, frames=frames, blit=False, repeat=False)
        anim.save(path, writer=PillowWriter(fps=fps), dpi=100)
    finally:
        plt.close(fig)


def plot_distance_band(logs: Sequence[RunLog], path: str) -> None:
    """Nearest-neighbour distance over time across Monte Carlo runs: mean and min–max band.

    Parameters
    ----------
    logs : runs of one scenario with different seeds (M >= 2); shorter runs are padded
        with their final distance
    """
    series = []
    for log in logs:
        series.append(nearest_distances(log.states[:, :, :2]).min(axis=1))
    T = max(len(v) for v in series)
    values = np.array([np.pad(v, (0, T - len(v)), mode="edge") for v in series])
    t = logs[0].dt * np.arange(T)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.fill_between(t, values.min(axis=0), values.max(axis=0), alpha=0.3, label="min–max over runs")
    ax.plot(t, values.mean(axis=0), label="mean")
    ax.axhline(2 * logs[0].safety_radius, color="tab:orange", linestyle="--", label="2 r_safety")
    ax.axhline(2 * logs[0].robot_radius, color="tab:red", linestyle=":", label="collision")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("closest pair distance (m)")
    ax.set_title(f"{logs[0].name}: {len(logs)} runs, noise level {logs[0].noise_level}")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)

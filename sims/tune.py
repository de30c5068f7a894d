"""Tune controller settings (constraint relaxation above all) over scenarios and noise.

``sqp-formation tune SCENARIO... --vary KEY=V1,V2 [--vary ...]`` runs the Cartesian
product of the varied settings through the sweep engine (``sims.sweep``: parallel,
resumable, one CSV row per trial) and reports, per setting (a combination of the varied
values):

- a table: runs reached, collisions, safety intrusions, the true constraints' worst
  violation per class (max and p95, mm), infeasible QPs, fallbacks, mean travel time and
  path, control-step time, and each class's largest multipliers (max and p99);
- the Pareto front over (worst violation, mean travel time, success rate): a setting is
  on it when no other is at least as good in all three and better in one;
- a scatter plot of the settings in (travel time, worst violation), success as colour,
  the front marked;
- a recommendation by the rule ``RULE``: the fastest setting with every run reached,
  no collision, no fallback, no failed trial and a worst violation within the tolerance.

Each scenario runs with its own horizon and sharing method (as ``run`` would); the
settings are applied with ``Scenario.with_settings`` (what ``--set`` does).
"""

import math
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sims import json_out
from sims.metrics import CONSTRAINT_CLASSES
from sims.noise import LEVELS
from sims.scenario import MAX_SEEDS
from sims.sweep_spec import Grid, Sweep, load_trial_scenario, parse_settings
from sqp_formation.errors import ConfigError

DEFAULT_TOLERANCE_MM = 10.0
RULE = (
    "the fastest setting (mean travel time) whose runs all reached, with 0 collisions, "
    "0 fallbacks, 0 failed trials and a worst violation <= {tolerance:g} mm"
)
_QP_CLASSES = ("obstacle", "robot", "map", "formation")


def parse_vary(texts: Sequence[str]) -> dict[str, list]:
    """``--vary KEY=V1,V2,...`` flags as {key: [values]} (values read as ``--set`` reads
    them: TOML, else a bare string).

    Parameters
    ----------
    texts : the flags' arguments; a key given twice has its values joined

    Returns
    -------
    key -> values, in the order given
    """
    out: dict[str, list] = {}
    for text in texts:
        key, sep, raw = text.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError("--vary", f"expected KEY=V1,V2,..., got {text!r}")
        items = [v.strip() for v in raw.split(",")]
        if not any(items):
            raise ConfigError(f"--vary {key}", "empty list of values")
        if not all(items):
            raise ConfigError(f"--vary {key}", f"empty value in {raw!r}")
        values = out.setdefault(key, [])
        for item in items:
            try:
                values.append(tomllib.loads(f"v = {item}")["v"])
            except tomllib.TOMLDecodeError:
                values.append(item)
    return out


def native_method(scenario) -> str:
    """The sweep's method name of a scenario's own sharing (``full``, ``exp2``, ...).

    Parameters
    ----------
    scenario : a ``Scenario``
    """
    a = scenario.controller.avoidance
    return {
        "position": "position",
        "full": "full",
        "exponential": f"exp{a.rate}",
        "uniform": f"uniform{a.stride}",
    }[a.sharing]


def tune_sweep(
    scenarios: Sequence[str],
    vary: dict[str, list],
    seeds: int = 5,
    noise: Sequence[int] = (0,),
    first_seed: int = 0,
) -> Sweep:
    """The sweep of a tune: one grid per scenario (its own horizon and method) with the
    varied settings as its ``set`` axis. Every input is checked here, before any trial.

    Parameters
    ----------
    scenarios : built-in names, files or ``circleM``
    vary : key -> values (``parse_vary``)
    seeds : seeds per cell, >= 1
    noise : process-noise levels (``sims.noise.LEVELS``)
    first_seed : the first seed
    """
    if not scenarios:
        raise ConfigError("scenario", "give at least one scenario")
    if not vary:
        raise ConfigError("--vary", "give at least one --vary KEY=V1,V2,...")
    if isinstance(seeds, bool) or not isinstance(seeds, int) or not 1 <= seeds <= MAX_SEEDS:
        raise ConfigError("--seeds", f"must be an integer 1..{MAX_SEEDS}, got {seeds!r}")
    if first_seed < 0:
        raise ConfigError("--first-seed", f"must be >= 0, got {first_seed}")
    noise = tuple(dict.fromkeys(noise))
    if not noise or any(level not in LEVELS for level in noise):
        raise ConfigError("--noise", f"each must be one of {list(LEVELS)}, got {list(noise)}")
    names = tuple(dict.fromkeys(scenarios))
    settings = parse_settings(vary, names, where="--vary", separator=" ")
    grids = []
    for name in names:
        scenario = load_trial_scenario(name)
        grids.append(
            Grid(
                scenarios=(name,),
                methods=(native_method(scenario),),
                horizons=(scenario.controller.mpc.horizon,),
                noise=noise,
                seeds=seeds,
                first_seed=first_seed,
                settings=settings,
            )
        )
    return Sweep("tune", tuple(grids))


# -- the report ------------------------------------------------------------------------
@dataclass
class SettingSummary:
    """The trials of one setting (over the scenarios given, or one of them), summarised.

    Attributes
    ----------
    settings : the setting as ``key=value`` joined by ``;``
    values : the aggregates (see ``summarise_setting``)
    on_front : on the Pareto front
    """

    settings: str
    values: dict = field(default_factory=dict)
    on_front: bool = False

    @property
    def label(self) -> str:
        """The setting without the ``relaxation.`` prefix, ``, `` between keys;
        ``(defaults)`` for none."""
        if not self.settings:
            return "(defaults)"
        return ", ".join(p.removeprefix("relaxation.") for p in self.settings.split(";"))


def _max(rows, column):
    v = [r[column] for r in rows if r.get(column) is not None]
    return max(v) if v else None


def _mean(rows, column):
    v = [r[column] for r in rows if r.get(column) is not None]
    return float(np.mean(v)) if v else None


def summarise_setting(rows: Sequence[dict]) -> dict:
    """Aggregates of the trial rows of one setting.

    Parameters
    ----------
    rows : typed rows of the results CSV (``sims.report_rows.load_rows``)

    Returns
    -------
    runs, errors, reached, success (reached / runs), collisions, intrusions, fallbacks,
    infeasible_qps and deadlocks (sums); ``<class>_max_mm`` (the largest violation of any
    run) and ``<class>_p95_mm`` (the largest of the runs' p95) per class; worst_mm (over
    the position classes); travel_time_s (mean over reached runs), path_m (mean);
    step_median_ms (median of the runs' medians), step_p95_ms (mean of their p95);
    ``<class>_y_max`` and ``<class>_y_p99`` (the largest of the runs' multiplier max and
    p99).
    """
    ok = [r for r in rows if r["status"] == "ok"]
    reached = [r for r in ok if r["reached"]]
    out = {
        "runs": len(rows),
        "errors": len(rows) - len(ok),
        "reached": len(reached),
        "success": len(reached) / len(rows) if rows else 0.0,
        "collisions": sum(r["collisions"] or 0 for r in ok),
        "intrusions": sum(r["safety_intrusions"] or 0 for r in ok),
        "fallbacks": sum(r["fallbacks"] or 0 for r in ok),
        "infeasible_qps": sum(r.get("infeasible_qps") or 0 for r in ok),
        "deadlocks": sum(bool(r["deadlock"]) for r in ok),
        "worst_mm": _max(ok, "worst_violation_mm"),
        "travel_time_s": _mean(reached, "travel_time_s"),
        "path_m": _mean(ok, "mean_path_length_m"),
        "step_median_ms": None,
        "step_p95_ms": _mean(ok, "step_time_p95_ms"),
    }
    medians = [r["step_time_median_ms"] for r in ok if r.get("step_time_median_ms") is not None]
    out["step_median_ms"] = float(np.median(medians)) if medians else None
    for name in CONSTRAINT_CLASSES:
        out[f"{name}_max_mm"] = _max(ok, f"{name}_violation_max_mm")
        out[f"{name}_p95_mm"] = _max(ok, f"{name}_violation_p95_mm")
    for name in _QP_CLASSES:
        out[f"{name}_y_max"] = _max(ok, f"{name}_multiplier_max")
        out[f"{name}_y_p99"] = _max(ok, f"{name}_multiplier_p99")
        out[f"{name}_slack_steps"] = sum(r.get(f"{name}_slack_steps") or 0 for r in ok)
    return out


def _objectives(v: dict) -> tuple[float, float, float]:
    """(worst violation, travel time, -success): all to be minimised."""
    worst = v["worst_mm"] if v["worst_mm"] is not None else math.inf
    time = v["travel_time_s"] if v["travel_time_s"] is not None else math.inf
    return worst, time, -v["success"]


def pareto_front(summaries: Sequence[SettingSummary]) -> None:
    """Mark the settings no other dominates in (worst violation, travel time, success).

    Parameters
    ----------
    summaries : the settings, marked in place (``on_front``)
    """
    objs = [_objectives(s.values) for s in summaries]
    for s, a in zip(summaries, objs, strict=True):
        s.on_front = not any(
            all(bi <= ai for ai, bi in zip(a, b, strict=True)) and b != a for b in objs
        )


def recommend(summaries: Sequence[SettingSummary], tolerance_mm: float):
    """The setting ``RULE`` picks, or None when none qualifies.

    Parameters
    ----------
    summaries : the settings (over all scenarios)
    tolerance_mm : the largest worst violation allowed (mm)
    """
    ok = [
        s
        for s in summaries
        if s.values["runs"]
        and s.values["reached"] == s.values["runs"]
        and s.values["collisions"] == 0
        and s.values["fallbacks"] == 0
        and s.values["errors"] == 0
        and (s.values["worst_mm"] or 0.0) <= tolerance_mm
    ]
    if not ok:
        return None
    return min(ok, key=lambda s: (s.values["travel_time_s"], s.values["worst_mm"] or 0.0))


@dataclass
class TuneReport:
    """What ``build_report`` found.

    Attributes
    ----------
    overall : per setting, over every scenario, in the sweep's setting order
    per_scenario : scenario -> per setting the sweep runs on it
    per_noise : (scenario, noise level) -> per setting
    recommended : the setting ``RULE`` picked over all scenarios, or None
    recommended_per_scenario : scenario -> the setting ``RULE`` picked there, or None
    tolerance_mm : the rule's tolerance
    uniform : every setting ran on the same scenarios and noise levels (so ``overall``
        compares like with like; a sweep file's grids may not)
    missing : trials of the sweep not in the results file
    """

    overall: list[SettingSummary]
    per_scenario: dict[str, list[SettingSummary]]
    per_noise: dict[tuple[str, int], list[SettingSummary]]
    recommended: SettingSummary | None
    recommended_per_scenario: dict[str, SettingSummary | None]
    tolerance_mm: float
    uniform: bool = True
    missing: int = 0

    @property
    def rule(self) -> str:
        """The recommendation rule with its tolerance."""
        return RULE.format(tolerance=self.tolerance_mm)


def _summaries(groups: dict, keys: Sequence, order: Sequence[str]) -> list[SettingSummary]:
    """One summary per setting of ``order`` that has rows under any of ``keys``, the
    front marked."""
    out = []
    for s in order:
        rows = [r for k in keys for r in groups.get((*k, s), [])]
        if rows:
            out.append(SettingSummary(s, summarise_setting(rows)))
    pareto_front(out)
    return out


def build_report(sweep: Sweep, rows: Sequence[dict], tolerance_mm: float) -> TuneReport:
    """Summaries per setting of the rows that belong to ``sweep`` (others are ignored).

    Parameters
    ----------
    sweep : the tune's sweep (``tune_sweep``, or a sweep file with ``set`` axes)
    rows : typed rows of the results CSV (the last row of a trial counts)
    tolerance_mm : the recommendation rule's tolerance (mm)
    """
    trials = sweep.trials()
    by_id = {r["trial_id"]: r for r in rows}
    order = list(dict.fromkeys(t.settings_text for t in trials))
    scenarios = list(dict.fromkeys(t.scenario for t in trials))
    cells = list(dict.fromkeys((t.scenario, t.noise) for t in trials))
    groups: dict[tuple[str, int, str], list[dict]] = {}
    covered: dict[str, set] = {}
    missing = 0
    for t in trials:
        covered.setdefault(t.settings_text, set()).add((t.scenario, t.noise))
        row = by_id.get(t.trial_id)
        if row is None:
            missing += 1
            continue
        groups.setdefault((t.scenario, t.noise, t.settings_text), []).append(row)
    overall = _summaries(groups, cells, order)
    per_scenario = {
        sc: _summaries(groups, [c for c in cells if c[0] == sc], order) for sc in scenarios
    }
    per_noise = {c: _summaries(groups, [c], order) for c in cells}
    return TuneReport(
        overall=overall,
        per_scenario=per_scenario,
        per_noise=per_noise,
        recommended=recommend(overall, tolerance_mm),
        recommended_per_scenario={sc: recommend(v, tolerance_mm) for sc, v in per_scenario.items()},
        tolerance_mm=tolerance_mm,
        uniform=len({frozenset(v) for v in covered.values()}) <= 1,
        missing=missing,
    )


def _f(value, digits=1) -> str:
    if value is None:
        return "–"
    if isinstance(value, float) and not math.isfinite(value):
        return "–"
    return f"{value:.{digits}f}"


def _classes_present(summaries) -> list[str]:
    return [
        c
        for c in CONSTRAINT_CLASSES
        if any(s.values.get(f"{c}_max_mm") is not None for s in summaries)
    ]


def text_table(summaries: Sequence[SettingSummary]) -> str:
    """The settings as a fixed-width text table (``*`` marks the Pareto front).

    Parameters
    ----------
    summaries : the settings to list
    """
    classes = [c for c in _classes_present(summaries) if c != "speed"]
    width = min(70, max([len("setting"), *(len(s.label) for s in summaries)]) + 1)
    head = (
        f"{'':2}{'#':>3} {'setting':<{width}}{'reached':>9}{'coll':>5}{'intr':>6}{'worst':>8}"
        + "".join(f"{c[:5] + ' max':>11}" for c in classes)
        + f"{'infeas':>7}{'fallb':>6}{'time s':>8}{'path m':>8}{'step ms':>9}{'p95':>7}"
    )
    lines = [head]
    for i, s in enumerate(summaries, 1):
        v = s.values
        lines.append(
            f"{'*' if s.on_front else ' ':2}{i:>3} {s.label[: width - 1]:<{width}}"
            f"{v['reached']:>4}/{v['runs']:<4}{v['collisions']:>5}{v['intrusions']:>6}"
            f"{_f(v['worst_mm']):>8}"
            + "".join(f"{_f(v[f'{c}_max_mm']):>11}" for c in classes)
            + f"{v['infeasible_qps']:>7}{v['fallbacks']:>6}{_f(v['travel_time_s'], 2):>8}"
            f"{_f(v['path_m'], 2):>8}{_f(v['step_median_ms'], 2):>9}{_f(v['step_p95_ms'], 1):>7}"
        )
    return "\n".join(lines)


def markdown_table(summaries: Sequence[SettingSummary]) -> str:
    """The settings as a markdown table with every column (``*`` marks the front).

    Parameters
    ----------
    summaries : the settings to list
    """
    classes = _classes_present(summaries)
    ys = [c for c in _QP_CLASSES if any(s.values.get(f"{c}_y_max") is not None for s in summaries)]
    cols = (
        ["", "#", "setting", "reached", "collisions", "intrusions", "worst mm"]
        + [f"{c} max/p95 mm" for c in classes]
        + ["infeasible QPs", "fallbacks", "deadlocks", "travel time s", "path m"]
        + ["step median/p95 ms"]
        + [f"{c} y max/p99" for c in ys]
    )
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for i, s in enumerate(summaries, 1):
        v = s.values
        cells = (
            ["*" if s.on_front else "", str(i), s.label, f"{v['reached']}/{v['runs']}"]
            + [str(v["collisions"]), str(v["intrusions"]), _f(v["worst_mm"])]
            + [f"{_f(v[f'{c}_max_mm'])} / {_f(v[f'{c}_p95_mm'])}" for c in classes]
            + [str(v["infeasible_qps"]), str(v["fallbacks"]), str(v["deadlocks"])]
            + [_f(v["travel_time_s"], 2), _f(v["path_m"], 2)]
            + [f"{_f(v['step_median_ms'], 2)} / {_f(v['step_p95_ms'], 1)}"]
            + [f"{_f(v[f'{c}_y_max'], 0)} / {_f(v[f'{c}_y_p99'], 0)}" for c in ys]
        )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _pick_text(pick: SettingSummary | None, summaries: Sequence[SettingSummary]) -> str:
    if pick is None:
        return "none of the settings meets the rule (see the front)"
    v = pick.values
    return (
        f"#{summaries.index(pick) + 1} {pick.label or '(defaults)'} (travel time "
        f"{_f(v['travel_time_s'], 2)} s, worst violation {_f(v['worst_mm'])} mm, "
        f"{v['reached']}/{v['runs']} reached)"
    )


def recommendation_text(report: TuneReport) -> str:
    """The rule, and the setting it picks (or that none qualifies): over all scenarios
    when every setting ran on the same ones, else per scenario.

    Parameters
    ----------
    report : the tune's report
    """
    lines = [f"recommendation rule: {report.rule}"]
    if report.uniform:
        lines.append(f"recommended: {_pick_text(report.recommended, report.overall)}")
    if not report.uniform or len(report.per_scenario) > 1:
        for sc, pick in report.recommended_per_scenario.items():
            lines.append(f"recommended for {sc}: {_pick_text(pick, report.per_scenario[sc])}")
    return "\n".join(lines)


def _panel(ax, summaries: Sequence[SettingSummary], tolerance_mm: float, title: str):
    """One scatter of settings: travel time against worst violation, the front ringed."""
    pts = []
    for i, s in enumerate(summaries, 1):
        v = s.values
        if v["travel_time_s"] is None:
            continue
        pts.append((v["travel_time_s"], v["worst_mm"] or 0.0, v["success"], s.on_front, i))
    sc = None
    if pts:
        x, y, c, front, idx = (np.array(a) for a in zip(*pts, strict=True))
        sc = ax.scatter(x, y, c=c, cmap="viridis", vmin=0, vmax=1, s=50, zorder=3)
        if front.any():
            order = np.argsort(x[front])
            ax.plot(x[front][order], y[front][order], "r--", lw=1, zorder=2)
            ax.scatter(
                x[front],
                y[front],
                s=160,
                facecolors="none",
                edgecolors="r",
                zorder=4,
                label="Pareto front",
            )
        for xi, yi, i in zip(x, y, idx, strict=True):
            ax.annotate(
                str(int(i)), (xi, yi), textcoords="offset points", xytext=(5, 3), fontsize=8
            )
    ax.axhline(tolerance_mm, color="grey", lw=0.8, ls=":", label="tolerance")
    ax.set_yscale("symlog", linthresh=1.0)
    top = max([tolerance_mm, *(p[1] for p in pts)])
    ax.set_ylim(0.0, 3.0 * top)
    ax.set_xlabel("mean travel time of reached runs (s)")
    ax.set_ylabel("worst violation (mm)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    return sc


def plot_front(report: TuneReport, path: Path) -> None:
    """Scatter of the settings: mean travel time against worst violation, success as
    colour, the Pareto front ringed and joined, each point numbered as in its table; one
    panel over all scenarios, or one per scenario when the settings ran on different
    scenarios.

    Parameters
    ----------
    report : the tune's report
    path : the PNG to write
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("all scenarios", report.overall)] if report.uniform else []
    if not report.uniform or len(report.per_scenario) > 1:
        panels += list(report.per_scenario.items())
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(5.2 * cols, 4.2 * rows), squeeze=False, layout="constrained"
    )
    sc = None
    for ax, (title, summaries) in zip(axes.flat, panels, strict=False):
        sc = _panel(ax, summaries, report.tolerance_mm, title) or sc
    for ax in list(axes.flat)[len(panels) :]:
        ax.set_visible(False)
    if sc is not None:
        fig.colorbar(sc, ax=axes, label="success rate (reached / runs)", shrink=0.8)
    axes.flat[0].legend(loc="upper right", fontsize=8)
    fig.suptitle("settings: travel time against worst true-constraint violation")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(report: TuneReport, out: Path, results: Path, plot: bool = True) -> Path:
    """Write ``tune.md``, ``tune.json`` and (with matplotlib) ``pareto.png`` into ``out``.

    Parameters
    ----------
    report : the tune's report
    out : the directory (created)
    results : the results CSV the report was built from (named in the report)
    plot : write the scatter plot

    Returns
    -------
    The path of ``tune.md``.
    """
    out.mkdir(parents=True, exist_ok=True)
    md = [
        "# Tune report",
        "",
        f"Results: `{results}`" + (f" ({report.missing} trials missing)" if report.missing else ""),
        "",
        "`*`: on the Pareto front over (worst violation, mean travel time, success rate). "
        "Violations are of the true constraints, from the logged true states (mm; max of "
        "the runs' max / max of the runs' p95). y: the largest multiplier |y| of a class's "
        "rows (cost per m): a hard class's max is the l1 weight above which a soft class "
        "reproduces the hard solution. An empty setting is the scenario's defaults.",
        "",
    ]
    if report.uniform:
        md += ["## All scenarios", "", markdown_table(report.overall), ""]
    for sc, rows in report.per_scenario.items():
        md += [f"## {sc}", "", markdown_table(rows), ""]
        noises = [n for (s, n) in report.per_noise if s == sc]
        if len(noises) > 1:
            for n in noises:
                md += [f"### {sc}, noise {n}", "", markdown_table(report.per_noise[sc, n]), ""]
    md += ["## Recommendation", "", *recommendation_text(report).splitlines(), ""]
    if plot:
        plot_front(report, out / "pareto.png")
        md += ["![Pareto front](pareto.png)", ""]
    path = out / "tune.md"
    path.write_text("\n".join(md))
    data = {
        "rule": report.rule,
        "uniform": report.uniform,
        "recommended": None if report.recommended is None else report.recommended.settings,
        "recommended_per_scenario": {
            sc: None if pick is None else pick.settings
            for sc, pick in report.recommended_per_scenario.items()
        },
        "missing": report.missing,
        "overall": [_entry(s) for s in report.overall],
        "per_scenario": {sc: [_entry(s) for s in v] for sc, v in report.per_scenario.items()},
        "per_noise": [
            {"scenario": sc, "noise": n, "settings": [_entry(s) for s in v]}
            for (sc, n), v in report.per_noise.items()
        ],
    }
    json_out.write(out / "tune.json", data)
    return path


def _entry(s: SettingSummary) -> dict:
    return {"settings": s.settings, "on_front": s.on_front, **s.values}

"""``bench --against REV``: the same benchmark at a git revision and here, alternated.

A ratio of two benchmark runs made minutes apart on a shared machine says little: the
same ``bench swap4`` moved by 40 % within minutes here. Issue 20's "before and after,
alternated back to back" is this: the revision's tree is exported (``git archive``, no
work tree left behind), and its own ``sqp-formation bench`` and this one run the same
arguments in turn, ``rounds`` times, each in a fresh process. The order alternates (the
revision first in odd rounds, this version in even ones): on a machine whose speed drifts
within minutes a fixed order biases every round the same way. Each round's ratio of step
medians (here / there) is reported, their median, and the ratio of the two sides' fastest
rounds (the machine's slow phases taken out).

Both benches run under ``sims/bench_recorder.py``, which keeps every closed loop's
robot-step times, so the per-step minimum (``sims.bench``: each robot-step's fastest run,
the machine's noise taken out) is taken for both sides, also for a revision whose bench
predates it: per round, and over all rounds of a side (every run of a side steps the same
closed loop).
"""

import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import numpy as np

from sims.bench import minima_ratio, per_step_minima
from sqp_formation.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
"""The directory holding ``sims``, ``sqp_formation`` and ``linearize`` (a git checkout for
``--against``)."""

OWN_OPTIONS = ("--against", "--rounds", "--json", "--markdown")
"""``bench`` options that belong to the comparison, not to the benchmark it repeats."""


def without_options(argv: list[str], options=OWN_OPTIONS) -> list[str]:
    """``argv`` without ``options`` and their values.

    Parameters
    ----------
    argv : ``bench``'s arguments as given
    options : long options to drop, with their values (``--opt V`` and ``--opt=V``); a
        prefix of one counts as that option, as argparse reads it (``--rou 2``; no other
        ``bench`` option starts like them)

    Returns
    -------
    The remaining arguments, in their order.
    """
    out, skip = [], False
    for arg in argv:
        name = arg.split("=", 1)[0]
        ours = len(name) > 2 and name.startswith("--") and any(o.startswith(name) for o in options)
        if skip:
            skip = False
        elif ours:
            skip = "=" not in arg
        else:
            out.append(arg)
    return out


def resolve(revision: str, root: Path = ROOT) -> str:
    """The commit id of ``revision`` in the checkout at ``root``, or a ConfigError naming
    ``against``."""
    try:
        found = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--verify", "--quiet", f"{revision}^{{commit}}"],
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        raise ConfigError("against", f"git is needed to export {revision!r}: {err}") from None
    if found.returncode != 0:
        raise ConfigError("against", f"{revision!r} is not a commit of the checkout at {root}")
    return found.stdout.strip()


def export(commit: str, into: Path, root: Path = ROOT) -> Path:
    """The tree of ``commit`` written below ``into`` (``git archive``).

    Parameters
    ----------
    commit : a commit id of the checkout at ``root``
    into : an existing directory (a temporary one: nothing else cleans it up)
    root : the checkout

    Returns
    -------
    The exported tree's root directory.
    """
    tree = into / commit[:12]
    tree.mkdir(parents=True)
    archive = into / "tree.tar"
    with archive.open("wb") as f:
        done = subprocess.run(
            ["git", "-C", str(root), "archive", "--format=tar", commit],
            stdout=f,
            stderr=subprocess.PIPE,
            timeout=120,
        )
    if done.returncode != 0:
        said = (done.stderr.decode().strip().splitlines() or ["(no output)"])[-1]
        raise ConfigError("against", f"git archive {commit[:12]} failed: {said}")
    with tarfile.open(archive) as tar:
        if hasattr(tarfile, "data_filter"):  # Python 3.11.4 and later
            tar.extractall(tree, filter="data")
        else:  # git archive of our own checkout: no links out of the tree
            tar.extractall(tree)
    archive.unlink()
    return tree


def _absolute_scenario(argv: list[str], scenario: str | None) -> list[str]:
    """``argv`` with the ``scenario`` argument made absolute where it is a file's path
    (both processes run in another directory)."""
    if scenario is None or not Path(scenario).exists():
        return argv
    return [str(Path(a).resolve()) if a == scenario else a for a in argv]


RECORDER = Path(__file__).resolve().parent / "bench_recorder.py"
"""The script both sides' benches run under (it keeps their runs' step times)."""


def _bench_once(tree: Path | None, argv: list[str], out: Path) -> tuple[list[dict], list[dict]]:
    """One ``bench`` process, under ``RECORDER``.

    Parameters
    ----------
    tree : the revision's exported tree, or None for this version
    argv : ``bench``'s arguments
    out : where the process writes its JSON (its runs' times beside it, ``.runs.json``)

    Returns
    -------
    Its result rows (``sims.bench`` layout) and its runs (``bench_recorder``'s layout).
    """
    root = ROOT if tree is None else tree
    raw = out.with_suffix(".runs.json")
    command = [sys.executable, str(RECORDER), str(root), str(raw), *argv, "--json", str(out)]
    # the side's code first on the path (before the user's own), and its working directory
    path = os.pathsep.join(p for p in (str(root), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONPATH": path}
    done = subprocess.run(command, cwd=root, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        where = "the revision" if tree is not None else "this version"
        last = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise ConfigError("against", f"bench of {where} failed: {last}")
    return json.loads(out.read_text())["results"], json.loads(raw.read_text())["runs"]


def _runs_of(row: dict, runs: list[dict]) -> list[dict]:
    """The recorded runs of ``row``'s setting (scenario, robots, horizon)."""
    return [
        r
        for r in runs
        if r["scenario"] == row["scenario"]
        and r["robots"] == row.get("robots", r["robots"])
        and r["horizon"] == row.get("horizon", r["horizon"])
    ]


def step_minima(runs: list[dict]) -> dict | None:
    """Each robot-step's fastest time over ``runs`` (``bench_recorder``'s), summarised as
    ``sims.bench.per_step_minima`` does; None for fewer than two runs, or runs that are not
    one closed loop: different lengths or different trajectories (``fingerprint``), as a
    solver time limit can make them. A run without a fingerprint (the recorder could not
    take one) is no closed loop to compare."""
    if len(runs) < 2 or len({len(r["step"]) for r in runs}) != 1:
        return None
    prints = {r.get("fingerprint") for r in runs}
    if len(prints) != 1 or None in prints:
        return None
    step = np.array([r["step"] for r in runs])
    return per_step_minima(step, np.array([r["solver"] for r in runs]))


SETTING = ("scenario", "robots", "horizon", "solver")
"""The fields of a result row that name its setting."""


def _match(row: dict, rows: list[dict]) -> dict | None:
    """The row of ``rows`` with ``row``'s setting, on the fields both have (an older
    revision's rows may lack some), or None."""
    for other in rows:
        common = [f for f in SETTING if f in row and f in other]
        if "scenario" in common and all(row[f] == other[f] for f in common):
            return other
    return None


def compare(revision: str, argv: list[str], rounds: int = 4, scenario: str | None = None) -> dict:
    """Run ``bench argv`` at ``revision`` and here, alternated ``rounds`` times.

    Parameters
    ----------
    revision : a git revision of the checkout this code is in (a commit, tag, branch)
    argv : ``bench``'s arguments, without ``OWN_OPTIONS``
    rounds : rounds of one run each, the revision first in odd rounds, this version in
        even ones (an even count balances the order)
    scenario : the scenario argument among ``argv``, made absolute if it is a file

    Returns
    -------
    ``{"against": commit, "rounds": rounds, "settings": [...]}``, one entry per setting
    (scenario, robots, horizon, solver) with per round which side ran first, the two step
    medians and p95s, the solver medians and the ratio here / there; ``ratio_median``, the
    median of the rounds' ratios; ``ratio_fastest``, this version's fastest round's step
    median over the revision's; ``ratio_min_median``, the median of the rounds' ratios of
    per-step minima (``ratio_min``; None with one repeat); ``step_min``, each side's per-step
    minima over all its runs (``step_minima``), and ``ratio_min_all``, their ratio.
    """
    if rounds < 1:
        raise ConfigError("rounds", f"must be >= 1, got {rounds}")
    commit = resolve(revision)
    argv = _absolute_scenario(argv, scenario)
    per: dict[tuple, list] = {}
    with tempfile.TemporaryDirectory(prefix="sqp-bench-against-") as tmp:
        tree = export(commit, Path(tmp))
        for r in range(rounds):
            revision_first = r % 2 == 0
            sides = [(tree, "there"), (None, "here")]
            results = {}
            for side_tree, side in sides if revision_first else sides[::-1]:
                results[side] = _bench_once(side_tree, argv, Path(tmp) / f"{side}_{r}.json")
            first = "there" if revision_first else "here"
            (there_rows, there_runs), (here_rows, here_runs) = results["there"], results["here"]
            for row in here_rows:
                other = _match(row, there_rows)
                if other is not None:
                    key = tuple(row[f] for f in SETTING)
                    runs = (_runs_of(other, there_runs), _runs_of(row, here_runs))
                    per.setdefault(key, []).append((other, row, first, runs))
    if not per:
        raise ConfigError("against", f"{revision!r} reported no setting that this bench ran")
    settings = []
    for (scenario, robots, horizon, solver), pairs in per.items():
        entries = [
            {
                "first": first,
                "there_step_median_ms": a["step_time_ms"]["median"],
                "there_step_p95_ms": a["step_time_ms"]["p95"],
                "there_solver_median_ms": a["solver_time_ms"]["median"],
                "here_step_median_ms": b["step_time_ms"]["median"],
                "here_step_p95_ms": b["step_time_ms"]["p95"],
                "here_solver_median_ms": b["solver_time_ms"]["median"],
                "ratio": b["step_time_ms"]["median"] / a["step_time_ms"]["median"],
                "ratio_min": minima_ratio(step_minima(runs[0]), step_minima(runs[1])),
            }
            for a, b, first, runs in pairs
        ]
        # every run of a side, all rounds together: the same closed loop each time
        overall = {
            side: step_minima([r for *_, runs in pairs for r in runs[i]])
            for i, side in enumerate(("there", "here"))
        }
        least = [e["ratio_min"] for e in entries]
        fastest = min(e["here_step_median_ms"] for e in entries) / min(
            e["there_step_median_ms"] for e in entries
        )
        settings.append(
            {
                "scenario": scenario,
                "robots": robots,
                "horizon": horizon,
                "solver": solver,
                "rounds": entries,
                "ratio_median": float(np.median([e["ratio"] for e in entries])),
                "ratio_fastest": float(fastest),
                "step_min": overall,
                "ratio_min_all": minima_ratio(overall["there"], overall["here"]),
                "ratio_min_median": None if None in least else float(np.median(least)),
            }
        )
    return {"against": commit, "rounds": rounds, "settings": settings}


def table(result: dict) -> str:
    """The terminal table: per setting and round the revision's and this version's step
    median / p95, the ratio and which ran first, then the setting's summary (``_summary``)."""
    lines = [
        f"against {result['against'][:12]}, {_rounds(result['rounds'])} alternated (the "
        "revision first in odd rounds); ms per robot-step; ratio = step medians, here / there"
    ]
    for s in result["settings"]:
        name = f"{s['scenario']} M={s['robots']} N={s['horizon']} {s['solver']}"
        for i, e in enumerate(s["rounds"], 1):
            lines.append(
                f"  {name} round {i}: there {e['there_step_median_ms']:.3f} / "
                f"{e['there_step_p95_ms']:.3f}, here {e['here_step_median_ms']:.3f} / "
                f"{e['here_step_p95_ms']:.3f}, ratio {e['ratio']:.2f} ({_first(e)})"
            )
        lines.append(f"  {name}: {_summary(s)}")
    return "\n".join(lines)


def _summary(setting: dict) -> str:
    """A setting's median ratio, that of the fastest rounds, the median of the rounds'
    per-step-minimum ratios, and the per-step minima over all rounds (both sides' medians
    and p95s), where there are some."""
    text = (
        f"median ratio {setting['ratio_median']:.2f}, of the fastest rounds "
        f"{setting['ratio_fastest']:.2f}"
    )
    per_round = setting["ratio_min_median"]
    if per_round is not None:
        text += f", of the rounds' per-step minima {per_round:.2f}"
    least = setting["ratio_min_all"]
    if least is None:
        return text
    there, here = setting["step_min"]["there"], setting["step_min"]["here"]
    return (
        f"{text}; per-step minima over all rounds {least:.2f} (step median / p95, outside "
        f"the solver: there {_minima(there)}; here {_minima(here)})"
    )


def _minima(side: dict) -> str:
    """One side's per-step minima in words: step median / p95, outside the solver (ms)."""
    step = side["step_time_ms"]
    return f"{step['median']:.3f} / {step['p95']:.3f}, {side['outside_solver_ms']['median']:.3f}"


def _first(entry: dict) -> str:
    """Which side of a round ran first, in words."""
    return "revision first" if entry["first"] == "there" else "this first"


def _rounds(count: int) -> str:
    return f"{count} round" if count == 1 else f"{count} rounds"


def markdown(result: dict) -> str:
    """The markdown table of ``table``'s rounds, then each setting's summary (``_summary``)."""
    head = (
        f"Against {result['against'][:12]}, {_rounds(result['rounds'])} alternated:\n\n"
        "| scenario | M | N | solver | round | there: step median / p95 (ms) "
        "| here: step median / p95 (ms) | here / there |\n"
        "|---|---|---|---|---|---|---|---|\n"
    )
    lines = [
        f"| {s['scenario']} | {s['robots']} | {s['horizon']} | {s['solver']} | {i} ({_first(e)}) "
        f"| {e['there_step_median_ms']:.3f} / {e['there_step_p95_ms']:.3f} "
        f"| {e['here_step_median_ms']:.3f} / {e['here_step_p95_ms']:.3f} | {e['ratio']:.2f} |"
        for s in result["settings"]
        for i, e in enumerate(s["rounds"], 1)
    ]
    medians = [
        f"- {s['scenario']}, M = {s['robots']}, N = {s['horizon']}: {_summary(s)}"
        for s in result["settings"]
    ]
    return head + "\n".join(lines) + "\n\n" + "\n".join(medians) + "\n"

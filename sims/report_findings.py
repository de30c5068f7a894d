"""Findings of a sweep: each claim of the thesis with a verdict computed by a stated rule.

``findings(rows)`` returns one :class:`Finding` per claim (sampled sharing against full
sharing, position against trajectory sharing, MPC against BVC), each with the rule that
decides it, the verdict (``holds``, ``does not hold`` or ``not enough data``) and the
numbers behind it.
"""

from collections.abc import Iterable
from dataclasses import dataclass

from sims import thesis_numbers
from sims.report_rows import (
    Cell,
    Cells,
    Row,
    _cell,
    _key_order,
    _mean,
    _pair_keys,
    _sd,
    group_cells,
)

TRAJECTORY_METHODS = ("full", "exp2")

PATH_TOLERANCE = 0.03  # exp2 may be this much longer than full (relative) for claim a

HOLDS = "holds"
DOES_NOT_HOLD = "does not hold"
NOT_ENOUGH = "not enough data"


@dataclass(frozen=True)
class Finding:
    """A thesis claim, the rule that decides it, the verdict and the numbers behind it."""

    key: str
    claim: str
    rule: str
    verdict: str
    summary: str
    evidence: tuple[str, ...] = ()


def _where(scenario: str, horizon: int, noise: int | None = None) -> str:
    """Short label of a cell, e.g. ``swap2 N=20 noise 1``."""
    text = f"{scenario} N={horizon}"
    return text if noise is None else f"{text} noise {noise}"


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


def _exp2_lower_than_full(
    cells: Cells, statistic, noises: tuple[int, ...] | None = None
) -> list[tuple[bool, str]]:
    """Per (scenario, N, noise) cell with both: is exp2's statistic below full's?

    ``statistic(cell) -> (value or None, unit text)``; returns (lower, description) pairs.
    """
    compared: list[tuple[bool, str]] = []
    for s, h, z in _pair_keys(cells, "exp2", "full", noises=noises):
        (a, fmt), (b, _) = (statistic(_cell(cells, s, m, h, z)) for m in ("exp2", "full"))
        if a is not None and b is not None:
            compared.append((a < b, f"{_where(s, h, z)}: {fmt.format(a=a, b=b)}"))
    return compared


def _lower_finding(key: str, claim: str, rule: str, compared, what: str, none: str) -> Finding:
    """Holds if exp2 is lower in every compared cell; ``what`` names the statistic
    in the summary ("" or e.g. "sd ")."""
    if not compared:
        return Finding(key, claim, rule, NOT_ENOUGH, none)
    lower = sum(ok for ok, _ in compared)
    verdict = HOLDS if lower == len(compared) else DOES_NOT_HOLD
    summary = f"exp2 {what}lower in {lower} of {len(compared)} cells"
    evidence = tuple(f"{text} ({'lower' if ok else 'not lower'})" for ok, text in compared)
    return Finding(key, claim, rule, verdict, summary, evidence)


def _finding_sampled_time(cells: Cells) -> Finding:
    """Claim a (time): exponential sampling lowers the mean computation time."""
    claim = "Sampled trajectory sharing (exp2) needs less computation time than full sharing"
    rule = (
        "holds if exp2's mean computation time is lower than full's in every (scenario, N, "
        "noise) cell with completed trials of both"
    )
    compared = _exp2_lower_than_full(
        cells,
        lambda c: (_mean(c.completed, "step_time_mean_ms"), "exp2 {a:.3f} ms, full {b:.3f} ms"),
    )
    return _lower_finding("a2", claim, rule, compared, "", "no cell with completed trials of both")


def _finding_variance(cells: Cells) -> Finding:
    """Claim b: exponential sampling gives less spread in path length under noise."""
    claim = "Under noise, sampled sharing (exp2) gives less variance in path length than full"
    rule = (
        "holds if the sample standard deviation of the mean path length of reached trials is "
        "lower for exp2 than for full in every (scenario, N) cell at noise 1 and 2 with at "
        "least two reached trials of each"
    )
    compared = _exp2_lower_than_full(
        cells,
        lambda c: (_sd(c.reached, "mean_path_length_m"), "sd exp2 {a:.4f} m, full {b:.4f} m"),
        noises=(1, 2),
    )
    return _lower_finding(
        "b", claim, rule, compared, "sd ", "no noisy cell with two reached of each"
    )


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

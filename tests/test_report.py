"""The sweep report: typed rows, thesis tables, figures, computed verdicts, bad input."""

import csv
import re
from pathlib import Path

import pytest
from matplotlib.axes import Axes

from sims.report import load_rows, write_report
from sims.report_figures import figure_against_noise
from sims.sweep import COLUMNS
from sqp_formation.errors import ConfigError

FIELDS = list(COLUMNS)  # the sweep's own schema, so the two cannot drift apart
PACKAGES = {("position", 20): 1, ("full", 20): 21, ("exp2", 20): 6, ("bvc", 0): 1}
PACKAGES |= {("position", 40): 1, ("full", 40): 41, ("exp2", 40): 7}


def _key(scenario: str, method: str, horizon: int, noise: int, seed: int) -> dict:
    return {
        "trial_id": f"{scenario}|{method}|N{horizon}|noise{noise}|seed{seed}",
        "scenario": scenario,
        "method": method,
        "horizon": horizon,
        "noise": noise,
        "seed": seed,
    }


def _trial(cell: tuple, seed: int, path: float, step: float, travel: float | None = 10.0, **kw):
    scenario, method, horizon, noise = cell
    row = dict.fromkeys(FIELDS, "")
    row |= _key(scenario, method, horizon, noise, seed)
    row |= {
        "status": "ok",
        "reached": travel is not None,
        "travel_time_s": "" if travel is None else travel,
        "mean_path_length_m": path,
        "energy": 2.0 * path,
        "step_time_mean_ms": step,
        "step_time_median_ms": step,
        "step_time_p95_ms": 1.5 * step,
        "solver_time_mean_ms": 0.8 * step,
        "collisions": kw.get("collisions", 0),
        "safety_intrusions": 0,
        "min_separation_m": 0.9,
        "fallbacks": 0,
        "deadlock": travel is None,
        "shared_packages": PACKAGES[(method, horizon)],
        "message_bytes": 100,
        "robots": 4 if scenario == "swap4" else 2,
        "steps": 120,
        "wall_time_s": 1.0,
    }
    return row


def _error(cell: tuple, seed: int, message: str, **filled) -> dict:
    row = dict.fromkeys(FIELDS, "")
    row |= _key(*cell, seed) | {"status": "error", "error": message} | filled
    return row


def _rows(exp2_n40_paths: tuple[float, float] = (4.0, 4.04)) -> list[dict]:
    """Two seeds per cell. exp2 vs full: path within 3 % at noise 0, faster everywhere, less
    spread at noise 1; position fails where trajectory sharing reaches; on swap4 MPC beats
    BVC at noise 0 but not at noise 1."""
    s20, s40, n20 = ("swap2", "x", 20, 0), ("swap2", "x", 40, 0), ("swap2", "x", 20, 1)

    def at(cell: tuple, method: str) -> tuple:
        return (cell[0], method, cell[2], cell[3])

    a, b = exp2_n40_paths
    return [
        _trial(at(s20, "position"), 0, 5.0, 1.0),
        _trial(at(s20, "position"), 1, 3.0, 1.2, travel=None),
        _trial(at(s20, "full"), 0, 4.0, 0.6),
        _trial(at(s20, "full"), 1, 4.2, 0.8),
        _trial(at(s20, "exp2"), 0, 4.05, 0.4),
        _trial(at(s20, "exp2"), 1, 4.10, 0.5),
        _error(at(s20, "exp2"), 2, "OSQP setup failed", step_time_mean_ms=99.0, reached=True),
        _trial(at(s40, "position"), 0, 5.0, 2.0),
        _trial(at(s40, "position"), 1, 5.0, 2.2, collisions=1),
        _trial(at(s40, "full"), 0, 4.0, 1.0),
        _trial(at(s40, "full"), 1, 4.0, 1.2),
        _trial(at(s40, "exp2"), 0, a, 0.7),
        _trial(at(s40, "exp2"), 1, b, 0.9),
        _trial(at(n20, "position"), 0, 3.0, 1.0, travel=None),
        _trial(at(n20, "position"), 1, 3.1, 1.0, travel=None),
        _trial(at(n20, "full"), 0, 4.0, 0.9),
        _trial(at(n20, "full"), 1, 4.6, 0.9),
        _trial(at(n20, "exp2"), 0, 4.1, 0.5),
        _trial(at(n20, "exp2"), 1, 4.2, 0.6),
        _trial(("swap4", "exp2", 20, 0), 0, 7.2, 1.2, travel=14.0),
        _trial(("swap4", "exp2", 20, 0), 1, 7.4, 1.4, travel=15.0),
        _trial(("swap4", "bvc", 0, 0), 0, 8.0, 0.1, travel=16.0),
        _trial(("swap4", "bvc", 0, 0), 1, 8.2, 0.2, travel=17.0),
        _trial(("swap4", "exp2", 20, 1), 0, 9.0, 1.3, travel=18.0),
        _trial(("swap4", "exp2", 20, 1), 1, 9.2, 1.3, travel=19.0),
        _trial(("swap4", "bvc", 0, 1), 0, 8.5, 0.15, travel=17.0),
        _trial(("swap4", "bvc", 0, 1), 1, 8.7, 0.15, travel=18.0),
        _error(("swap4", "bvc", 0, 1), 2, "scenario | bad"),
    ]


def _write(path: Path, rows: list[dict], fields: list[str] = FIELDS) -> Path:
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    return path


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("sweep")
    path = write_report(_write(tmp / "results.csv", _rows()), tmp / "out")
    assert path == tmp / "out" / "report.md"
    return path.parent


@pytest.fixture(scope="module")
def report(out_dir: Path) -> str:
    return (out_dir / "report.md").read_text(encoding="utf-8")


def _table_row(text: str, title: str, first: str) -> list[str]:
    """The entries of the row starting with ``first`` in the table under ``title``."""
    section = text.split(title, 1)[1].split("\n### ", 1)[0]
    for line in section.splitlines():
        entries = [e.strip() for e in re.split(r"(?<!\\)\|", line)[1:-1]]
        if entries and entries[0] == first:
            return entries
    raise AssertionError(f"no row {first!r} under {title!r}")


def _finding(text: str, key: str) -> str:
    return text.split(f"\n### {key}. ", 1)[1].split("\n### ", 1)[0].split("\n## ", 1)[0]


def test_load_rows_types_values_and_keeps_missing_as_none(tmp_path):
    rows = load_rows(_write(tmp_path / "r.csv", _rows()))
    assert len(rows) == 28
    first, not_reached, error = rows[0], rows[1], rows[6]
    assert first["horizon"] == 20 and isinstance(first["horizon"], int)
    assert first["reached"] is True and first["deadlock"] is False
    assert first["step_time_mean_ms"] == pytest.approx(1.0)
    assert first["trial_id"] == "swap2|position|N20|noise0|seed0"
    assert not_reached["reached"] is False and not_reached["travel_time_s"] is None
    assert error["status"] == "error" and error["energy"] is None
    assert error["formation_rms_error_m"] is None


def test_header_counts_trials_errors_and_grid(report):
    assert "- trials: 28 (26 completed, 2 errors)" in report
    assert "- scenarios: swap2, swap4" in report
    assert "- methods: position, full, exp2, bvc" in report
    assert "- horizons N: 0, 20, 40 (0: BVC, no prediction)" in report
    assert "- noise levels: 0, 1" in report
    assert "seeds per cell: 2–3" in report
    assert "| 1 | swap2\\|exp2\\|N20\\|noise0\\|seed2 | OSQP setup failed |" in report
    assert "scenario \\| bad" in report


def test_table_5_2_has_thesis_and_our_cells(report):
    title = "### Table 5.2"
    n20 = _table_row(report, title, "20")
    assert n20[1:] == [
        "0",
        "1 pkg · 39.12 ms",
        "1 pkg · 1.10 ms · 1/2 · 0 coll",
        "21 pkg · 37.11 ms",
        "21 pkg · 0.70 ms · 2/2 · 0 coll",
        "6 pkg · 35.95 ms",
        "6 pkg · 0.45 ms · 2/2 · 0 coll · 1 err",  # the error row (99 ms) is left out
    ]
    n40 = _table_row(report, title, "40")
    assert n40[3] == "1 pkg · 2.10 ms · 2/2 · 1 coll"
    assert n40[5] == "41 pkg · 1.10 ms · 2/2 · 0 coll"
    assert n40[7] == "7 pkg · 0.80 ms · 2/2 · 0 coll"
    assert "CasADi/IPOPT" in report and "OSQP" in report


def test_tables_without_data_show_a_dash(report):
    pentagon = _table_row(report, "### Table 5.4", "20")
    assert pentagon[2] == "1 pkg · NA"
    assert pentagon[3] == pentagon[5] == pentagon[7] == "—"
    narrow = _table_row(report, "### Table 5.3", "60")
    assert narrow[1] == "0" and narrow[4] == "61 pkg · 263.18 ms" and narrow[5] == "—"


def test_table_5_5_mpc_against_bvc(report):
    mpc = _table_row(report, "### Table 5.5", "MPC (exp2, N=20)")
    assert mpc[1:] == [
        "7.717 m",
        "7.300 m · 2/2 · 0 coll",
        "14.7 s",
        "14.5 s · 2/2 · 0 coll",
        "35 ms",
        "1.30 ms · 2/2 · 0 coll",
    ]
    bvc = _table_row(report, "### Table 5.5", "BVC")
    assert bvc[2] == "8.100 m · 2/2 · 0 coll" and bvc[4] == "16.5 s · 2/2 · 0 coll"
    assert bvc[6] == "0.15 ms · 2/2 · 0 coll"


def test_every_cell_listed_with_errors_counted(report):
    first = _table_row(report, "## All cells", "swap2")
    assert first[:8] == ["swap2", "position", "20", "0", "2", "0", "1/2", "0"]
    row = _table_row(report, "## All cells", "swap4")  # first swap4 cell: bvc, noise 0
    assert row[:8] == ["swap4", "bvc", "0", "0", "2", "0", "2/2", "0"]
    lines = [ln for ln in report.splitlines() if ln.startswith("| swap4 | bvc | 0 | 1 |")]
    assert lines == [
        "| swap4 | bvc | 0 | 1 | 3 | 1 | 2/2 | 0 | 0 | 0 | 8.600 ± 0.141 | 17.5 ± 0.7 "
        "| 0.150 ± 0.000 | 17.20 ± 0.28 |"
    ]


@pytest.mark.parametrize(
    ("key", "verdict", "numbers"),
    [
        ("a1", "holds", "worst of 2 cells: swap2 N=40, exp2 +0.5% against full"),
        ("a2", "holds", "exp2 lower in 3 of 3 cells"),
        ("b", "holds", "sd exp2 0.0707 m, full 0.4243 m (lower)"),
        ("c", "holds", "swap2 N=20 noise 0: position 1/2 (deadlocks: 1), full 2/2, exp2 2/2"),
        ("d1", "holds", "path MPC 7.300 m, BVC 8.100 m; travel time MPC 14.5 s, BVC 16.5 s"),
        ("d2", "does not hold", "MPC shorter and faster at 0 of 1 noise levels"),
        ("d3", "holds", "BVC cheaper at 2 of 2 noise levels"),
    ],
)
def test_findings_are_computed(report, key, verdict, numbers):
    section = _finding(report, key)
    assert f"Verdict: **{verdict}**" in section
    assert numbers in section
    assert "Rule: holds if" in section


def test_sampled_path_claim_fails_when_exp2_is_much_longer(tmp_path):
    csv_path = _write(tmp_path / "r.csv", _rows(exp2_n40_paths=(4.4, 4.4)))
    text = write_report(csv_path, tmp_path / "out").read_text(encoding="utf-8")
    section = _finding(text, "a1")
    assert "Verdict: **does not hold**" in section
    assert "swap2 N=40, exp2 +10.0% against full" in section


def test_findings_without_data_say_so(tmp_path):
    rows = [r for r in _rows() if r["scenario"] == "swap4"]
    text = write_report(_write(tmp_path / "r.csv", rows), tmp_path / "out").read_text()
    for key in ("a1", "a2", "b", "c"):
        assert "Verdict: **not enough data**" in _finding(text, key)
    assert "Verdict: **holds**" in _finding(text, "d1")


def test_figures_are_pngs_linked_from_the_report(out_dir, report):
    out = out_dir
    for name in ("fig5_1_swap2.png", "fig5_1_swap4.png", "fig5_2_swap2.png"):
        data = (out / name).read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 10_000
        assert f"]({name})" in report
    assert not (out / "fig5_5_narrow_passage.png").exists()
    assert "no figure, for: Fig. 5.5 style, narrow_passage at N = 40" in report
    assert "whiskers at the range" in report
    assert "position: noise 0 1/2, noise 1 0/2" in report


def test_boxes_hold_reached_trials_with_whiskers_at_the_range(tmp_path, monkeypatch):
    calls = []
    draw = Axes.boxplot

    def spy(self, data, **kw):
        calls.append((self, kw["positions"][0], sorted(data[0]), kw["whis"]))
        return draw(self, data, **kw)

    monkeypatch.setattr(Axes, "boxplot", spy)
    rows = load_rows(_write(tmp_path / "r.csv", _rows()))
    figure = figure_against_noise(rows, tmp_path / "f.png", "swap2", 20)
    assert figure is not None and figure.path.stat().st_size > 0
    assert {whis for *_, whis in calls} == {(0, 100)}
    paths = [(x, data) for ax, x, data, _ in calls if ax.get_title() == "Traveled path"]
    assert paths[0] == (pytest.approx(-0.2), [5.0])  # position, noise 0: the reached trial
    assert (pytest.approx(1.2), [4.0, 4.6]) in paths  # full, noise 1
    assert len(paths) == 5  # position never reached at noise 1: no box
    assert "position: noise 0 1/2, noise 1 0/2" in figure.caption


def test_a_method_that_never_reached_keeps_its_place_in_the_caption(tmp_path):
    rows = [r for r in load_rows(_write(tmp_path / "r.csv", _rows())) if r["noise"] == 1]
    figure = figure_against_noise(rows, tmp_path / "f.png", "swap2", 20)
    assert figure is not None
    assert "position: noise 1 0/2; full trajectory: noise 1 2/2" in figure.caption
    methods = ["uniform3", "exp3"]
    assert figure_against_noise(rows, tmp_path / "g.png", "swap2", 20, methods=methods) is None
    assert not (tmp_path / "g.png").exists()


@pytest.mark.parametrize(
    ("content", "field", "match"),
    [
        (None, "results_csv", "no such file"),
        ("", "results_csv", "empty"),
        (",".join(FIELDS) + "\n", "results_csv", "no trial rows"),
        ("missing:step_time_mean_ms", "results_csv.step_time_mean_ms", "column missing"),
        ("bad:horizon=twenty", "results_csv.horizon", "line 2"),
        ("bad:reached=yes", "results_csv.reached", "True or False"),
        ("bad:status=done", "results_csv.status", "'ok' or 'error'"),
        ("bad:travel_time_s=nan", "results_csv.travel_time_s", "line 2: expected a finite"),
        ("bad:step_time_mean_ms=-inf", "results_csv.step_time_mean_ms", "finite number"),
    ],
)
def test_bad_input_raises_config_error_naming_the_field(tmp_path, content, field, match):
    path = tmp_path / "results.csv"
    if content is not None and content.startswith("missing:"):
        column = content.split(":")[1]
        _write(path, _rows(), [f for f in FIELDS if f != column])
    elif content is not None and content.startswith("bad:"):
        column, value = content.split(":")[1].split("=")
        _write(path, [_rows()[0] | {column: value}])
    elif content is not None:
        path.write_text(content)
    with pytest.raises(ConfigError, match=match) as err:
        write_report(path, tmp_path / "out")
    assert err.value.field == field
    assert str(err.value).startswith(f"{field}: ")
    assert not (tmp_path / "out" / "report.md").exists()

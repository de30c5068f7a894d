"""Typed trial rows of a sweep results CSV, grouped into cells, and small statistics on them.

``load_rows(csv)`` reads the CSV written by ``sims/sweep.py`` (one row per trial) into typed
dicts; ``group_cells(rows)`` groups them by (scenario, method, horizon, noise) into
:class:`Cell` objects. Error rows (``status = error``) are kept and counted per cell; the
statistics helpers see only the rows they are given (completed or reached trials).
"""

import csv
import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sims.sweep import COLUMN_TYPES
from sims.sweep import KEY_COLUMNS as TRIAL_KEY
from sqp_formation.errors import ConfigError
from sqp_formation.validation import read_text

Row = dict[str, Any]
CellKey = tuple[str, str, int, int]  # scenario, method, horizon, noise

KEY_COLUMNS = (*TRIAL_KEY, "status")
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
    value = kind(text)
    if kind is float and not math.isfinite(value):  # a sweep writes a missing value as empty
        raise ValueError(f"expected a finite number, got {text!r}")
    return value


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
    with io.StringIO(read_text("results_csv", path), newline="") as handle:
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


# --- grouping and statistics ---------------------------------------------------------------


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

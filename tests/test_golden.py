"""The control step reproduces its golden records bit for bit (``tests/golden_records.py``).

Each record holds, for 40 closed-loop steps of one scenario, every QP the back-end was
handed (P, q, A, l, u) and every ``StepResult`` (command, plan, status, fallback,
iterations, violations, the message's bytes). A refactor must leave them identical; a
change that moves them rewrites them (``python -m tests.golden_records``) and says why,
with numbers, in its commit.

Bit for bit holds on the platform the records were made on (``golden_records.platform``),
and on a CPU that adds only AVX-512 to it: the records are then made afresh in a process
whose numpy dispatches no AVX-512 loop (``golden_records.without_avx512``), which gives
the recording platform's bits. With its AVX-512 loops numpy's ``arctan2`` rounds
differently in the last bit, and 40 closed-loop steps amplify that: circle 8's
iteration counts part from step 31 on, the converged driver's on swap4 from step 19.
Elsewhere (another CPU or library version) only the first ``FOREIGN_STEPS`` steps are
compared, before the amplification: their discrete fields (status, fallback, iteration
counts) exactly, their floats within ``ATOL``, the QP values and message bytes not at all.
That is weaker than bit for bit, on purpose: a record cannot say more on a platform whose
last bits differ.
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.golden_records import CASES, STEPS, emulable, path, platform, record, without_avx512

ATOL = 1e-5  # m, m/s, rad: far below any change a refactor could make by mistake
FOREIGN_STEPS = 10  # control steps compared on a foreign platform (before chaos amplifies)
QP_KEYS = ("P", "q", "A", "l", "u", "message")
ROOT = Path(__file__).resolve().parent.parent


def _equal(expected: np.ndarray, got: np.ndarray, exact: bool) -> bool:
    if exact or expected.dtype.kind != "f":
        return np.array_equal(expected, got)
    return expected.shape == got.shape and np.allclose(
        expected, got, rtol=0.0, atol=ATOL, equal_nan=True
    )


@pytest.fixture(scope="module")
def without_avx512_records(tmp_path_factory) -> Path:
    """Every case recorded afresh by a process whose numpy runs no AVX-512 loop."""
    into = tmp_path_factory.mktemp("golden")
    done = subprocess.run(
        [sys.executable, "-m", "tests.golden_records", "--into", str(into)],
        cwd=ROOT,
        env={**os.environ, **without_avx512()},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return into


def _fresh(case: str, recorded_on: str | None, request) -> tuple[dict, bool]:
    """(the fresh record of ``case``, whether it is to match bit for bit)."""
    if recorded_on == platform():
        return record(case), True
    if recorded_on is not None and emulable(recorded_on):
        stored = np.load(request.getfixturevalue("without_avx512_records") / path(case).name)
        assert str(stored["platform"]) == recorded_on, "numpy kept its AVX-512 loops"
        return {k: stored[k] for k in stored.files if k != "platform"}, True
    return record(case), False


def _first_steps(stored, fresh: dict, keys: list[str]) -> tuple[dict, dict]:
    """The step fields of the first ``FOREIGN_STEPS`` control steps of both records (the
    QP fields dropped)."""
    robot_steps = FOREIGN_STEPS * (stored["qp_iterations"].size // STEPS)
    cut_stored, cut_fresh = {}, {}
    for key in keys:
        if key in QP_KEYS or key.endswith("_sizes") or key == "robot":
            continue
        for source, target in ((stored, cut_stored), (fresh, cut_fresh)):
            value = source[key]
            if key + "_sizes" in stored.files:  # ragged, one entry per robot-step
                sizes = source[key + "_sizes"][:robot_steps]
                target[key + "_sizes"] = sizes
                target[key] = value[: int(sizes.sum())]
            else:
                target[key] = value[:robot_steps]
    return cut_stored, cut_fresh


@pytest.mark.parametrize("case", sorted(CASES))
def test_step_reproduces_golden_record(case, request):
    stored = np.load(path(case))
    recorded_on = str(stored["platform"]) if "platform" in stored.files else None
    fresh, exact = _fresh(case, recorded_on, request)
    keys = [k for k in stored.files if k != "platform"]
    assert sorted(fresh) == sorted(keys)
    expected_all = {k: stored[k] for k in keys}
    if not exact:
        expected_all, fresh = _first_steps(stored, fresh, keys)
        keys = [k for k in keys if k in expected_all]
    for key in keys:
        if key.endswith("_sizes") and not exact:
            continue  # compared with their arrays below
        expected, got = expected_all[key], fresh[key]
        if expected.dtype.kind == "f" and expected.ndim == 1 and key + "_sizes" in expected_all:
            sizes = expected_all[key + "_sizes"]
            assert np.array_equal(fresh[key + "_sizes"], sizes), f"{case}: {key} sizes differ"
            bounds = np.cumsum(sizes)[:-1]
            pairs = zip(np.split(expected, bounds), np.split(got, bounds), strict=True)
            bad = [i for i, (a, b) in enumerate(pairs) if not _equal(a, b, exact)]
            assert not bad, f"{case}: {key} differs first at entry {bad[0]} of {sizes.size}"
        else:
            assert _equal(expected, got, exact), f"{case}: {key} differs"

"""The control step reproduces its golden records bit for bit (``tests/golden_records.py``).

Each record holds, for 40 closed-loop steps of one scenario, every QP the back-end was
handed (P, q, A, l, u) and every ``StepResult`` (command, plan, status, fallback,
iterations, violations, the message's bytes). A refactor must leave them identical; a
change that moves them rewrites them (``python -m tests.golden_records``) and says why,
with numbers, in its commit.

Bit for bit holds on the platform the records were made on (``golden_records.platform``).
Elsewhere the last bits of numpy's SIMD math differ and 40 closed-loop steps amplify them
(records made on another machine: commands within 1e-6, plans within 3e-7, but P's
Gauss–Newton entries near the speed floor up to 3e-3 relative). There the discrete fields
(status, fallback, iteration counts) are still compared exactly, the step results' floats
within ``ATOL``, and the QP values and message bytes not at all.
"""

import numpy as np
import pytest

from tests.golden_records import CASES, path, platform, record

ATOL = 1e-5  # m, m/s, rad: far below any change a refactor could make by mistake
QP_KEYS = ("P", "q", "A", "l", "u", "message")


def _equal(expected: np.ndarray, got: np.ndarray, exact: bool) -> bool:
    if exact or expected.dtype.kind != "f":
        return np.array_equal(expected, got)
    return expected.shape == got.shape and np.allclose(
        expected, got, rtol=0.0, atol=ATOL, equal_nan=True
    )


@pytest.mark.parametrize("case", sorted(CASES))
def test_step_reproduces_golden_record(case):
    stored = np.load(path(case))
    exact = "platform" in stored.files and str(stored["platform"]) == platform()
    fresh = record(case)
    keys = [k for k in stored.files if k != "platform"]
    assert sorted(fresh) == sorted(keys)
    for key in keys:
        if key in QP_KEYS and not exact:
            continue
        expected, got = stored[key], fresh[key]
        if expected.dtype.kind == "f" and expected.ndim == 1 and key + "_sizes" in stored:
            sizes = stored[key + "_sizes"]
            assert np.array_equal(fresh[key + "_sizes"], sizes), f"{case}: {key} sizes differ"
            bounds = np.cumsum(sizes)[:-1]
            pairs = zip(np.split(expected, bounds), np.split(got, bounds), strict=True)
            bad = [i for i, (a, b) in enumerate(pairs) if not _equal(a, b, exact)]
            assert not bad, f"{case}: {key} differs first at entry {bad[0]} of {sizes.size}"
        else:
            assert _equal(expected, got, exact), f"{case}: {key} differs"

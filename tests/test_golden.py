"""The control step reproduces its golden records bit for bit (``tests/golden_records.py``).

Each record holds, for 40 closed-loop steps of one scenario, every QP the back-end was
handed (P, q, A, l, u) and every ``StepResult`` (command, plan, status, fallback,
iterations, violations, the message's bytes). A refactor must leave them identical; a
change that moves them rewrites them (``python -m tests.golden_records``) and says why,
with numbers, in its commit.
"""

import numpy as np
import pytest

from tests.golden_records import CASES, path, record


@pytest.mark.parametrize("case", sorted(CASES))
def test_step_reproduces_golden_record(case):
    stored = np.load(path(case))
    fresh = record(case)
    assert sorted(fresh) == sorted(stored.files)
    for key in stored.files:
        expected, got = stored[key], fresh[key]
        if expected.dtype.kind == "f" and expected.ndim == 1 and key + "_sizes" in stored:
            sizes = stored[key + "_sizes"]
            assert np.array_equal(fresh[key + "_sizes"], sizes), f"{case}: {key} sizes differ"
            bad = [
                i
                for i, (a, b) in enumerate(
                    zip(
                        np.split(expected, np.cumsum(sizes)[:-1]),
                        np.split(got, np.cumsum(sizes)[:-1]),
                        strict=True,
                    )
                )
                if not np.array_equal(a, b)
            ]
            assert not bad, f"{case}: {key} differs first at entry {bad[0]} of {sizes.size}"
        else:
            assert np.array_equal(expected, got), f"{case}: {key} differs"

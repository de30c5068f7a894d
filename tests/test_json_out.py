"""The command line's JSON files are strict JSON: a number that is not finite is null."""

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from sims import json_out


def _strict(text: str):
    def refuse(token):
        raise ValueError(token)

    return json.loads(text, parse_constant=refuse)


def test_non_finite_numbers_at_any_depth_are_null():
    data = {
        "median": float("nan"),
        "p95": math.inf,
        "rows": [{"x": -math.inf, "y": 1.5}, (np.float64("nan"), np.int64(3))],
        "array": np.array([1.0, np.nan]),
        "name": "n/a",
        "none": None,
        "flag": True,
    }
    back = _strict(json_out.dumps(data))
    assert back == {
        "median": None,
        "p95": None,
        "rows": [{"x": None, "y": 1.5}, [None, 3]],
        "array": [1.0, None],
        "name": "n/a",
        "none": None,
        "flag": True,
    }


def test_plain_json_refuses_what_json_out_writes_strictly():
    # the defect this module removes: json.dumps writes a bare NaN token
    with pytest.raises(ValueError, match="NaN"):
        _strict(json.dumps({"median": float("nan")}))
    assert _strict(json_out.dumps({"median": float("nan")})) == {"median": None}


@given(
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
        lambda inner: (
            st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4)
        ),
        max_leaves=20,
    )
)
def test_finite_values_are_kept_and_the_text_is_always_strict(data):
    back = _strict(json_out.dumps(data, indent=None))

    def expected(v):
        if isinstance(v, float):
            return v if math.isfinite(v) else None
        if isinstance(v, list):
            return [expected(x) for x in v]
        if isinstance(v, dict):
            return {k: expected(x) for k, x in v.items()}
        return v

    assert back == expected(data)


def test_write_ends_with_a_newline(tmp_path):
    path = tmp_path / "out.json"
    json_out.write(path, {"a": math.nan})
    assert path.read_text() == '{\n  "a": null\n}\n'


def test_rewrite_replaces_the_whole_file_and_keeps_a_link(tmp_path):
    """``rewrite`` writes beside the file and renames over it: the file is one document at
    every moment, no temporary file is left, and a link to the file stays a link."""
    target = tmp_path / "runs.json"
    link = tmp_path / "latest.json"
    target.write_text("{}\n")
    link.symlink_to(target)
    for n in range(3):
        json_out.rewrite(link, {"runs": list(range(n))})
        assert _strict(target.read_text()) == {"runs": list(range(n))}
    assert link.is_symlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest.json", "runs.json"]


def test_rewrite_of_an_unwritable_place_names_the_file(tmp_path):
    missing = tmp_path / "missing" / "runs.json"
    with pytest.raises(OSError, match=r"runs\.json"):
        json_out.rewrite(missing, {"runs": []})

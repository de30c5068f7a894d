import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from linearize.angles import wrap_angle
from sqp_formation.config import AvoidanceConfig
from sqp_formation.errors import ConfigError, DimensionError
from sqp_formation.messages import (
    HEADER_SIZE,
    SHARING_KINDS,
    PlanMessage,
    SharingPolicy,
    align,
    make_message,
)

FLOATS = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@st.composite
def messages(draw, nx=None):
    """A message made from a random plan with a random policy."""
    nx = draw(st.sampled_from([2, 3])) if nx is None else nx
    horizon = draw(st.integers(1, 80))
    policy = SharingPolicy(
        draw(st.sampled_from(SHARING_KINDS)), draw(st.integers(2, 5)), draw(st.integers(1, 7))
    )
    plan = draw(hnp.arrays(np.float64, (horizon + 1, nx), elements=FLOATS))
    return make_message(
        policy,
        sender=draw(st.integers(0, 2**16 - 1)),
        step=draw(st.integers(0, 2**32 - 1)),
        time=draw(FLOATS),
        plan_states=plan,
        horizon=horizon,
    )


def line_plan(horizon, start=(1.0, -2.0), velocity=(0.3, -0.7), heading=0.4):
    n = np.arange(horizon + 1)[:, None]
    xy = np.asarray(start) + n * np.asarray(velocity)
    return np.hstack([xy, np.full((horizon + 1, 1), heading)])


# --- sharing policies ------------------------------------------------------------------


@pytest.mark.parametrize(("horizon", "packages"), [(20, 6), (40, 7), (60, 7), (70, 8)])
def test_exponential_rate_2_package_counts_match_thesis_tables(horizon, packages):
    assert SharingPolicy("exponential", rate=2).indices(horizon).size == packages


@pytest.mark.parametrize("horizon", [1, 20, 40, 60, 70])
def test_full_and_position_package_counts(horizon):
    assert SharingPolicy("full").indices(horizon).tolist() == list(range(horizon + 1))
    assert SharingPolicy("position").indices(horizon).tolist() == [0]


def test_sampled_indices():
    assert SharingPolicy("exponential", rate=2).indices(20).tolist() == [0, 1, 2, 4, 8, 16]
    assert SharingPolicy("exponential", rate=3).indices(40).tolist() == [0, 1, 3, 9, 27]
    assert SharingPolicy("exponential", rate=2).indices(16).tolist() == [0, 1, 2, 4, 8]
    assert SharingPolicy("exponential").indices(1).tolist() == [0]
    uniform = SharingPolicy("uniform", stride=3).indices(40)
    assert uniform.size == 14
    assert uniform.tolist() == list(range(0, 40, 3))
    assert SharingPolicy("uniform", stride=1).indices(5).tolist() == [0, 1, 2, 3, 4]


def test_next_step_adds_index_one_where_it_is_missing():
    """The safety layer's sample: n = 1 joins every policy that does not share it."""
    assert SharingPolicy("position", next_step=True).indices(20).tolist() == [0, 1]
    assert SharingPolicy("uniform", stride=3, next_step=True).indices(10).tolist() == [
        0,
        1,
        3,
        6,
        9,
    ]
    for kind in ("full", "exponential"):
        plain = SharingPolicy(kind).indices(20)
        assert SharingPolicy(kind, next_step=True).indices(20).tolist() == plain.tolist()
    with pytest.raises(ConfigError, match="next_step"):
        SharingPolicy("full", next_step=1)


def test_with_the_safety_layer_the_configured_policy_shares_index_one():
    avoidance = AvoidanceConfig(sharing="position", safety_layer=True)
    assert avoidance.policy.indices(20).tolist() == [0, 1]
    plain = AvoidanceConfig(sharing="position", safety_layer=False)
    assert plain.policy.indices(20).tolist() == [0]


@given(
    st.sampled_from(SHARING_KINDS),
    st.integers(2, 6),
    st.integers(1, 9),
    st.integers(1, 500),
    st.booleans(),
)
def test_indices_are_increasing_from_zero_within_horizon(kind, rate, stride, horizon, nxt):
    idx = SharingPolicy(kind, rate, stride, next_step=nxt).indices(horizon)
    assert idx.dtype.kind == "i"
    assert idx[0] == 0 and idx[-1] <= horizon
    assert np.all(np.diff(idx) > 0)
    if nxt:
        assert idx[1] == 1
    if kind in ("exponential", "uniform") and horizon > 1:
        assert idx[-1] < horizon


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kind": "sampled"}, "sharing"),
        ({"kind": "Full"}, "sharing"),
        ({"kind": "exponential", "rate": 1}, "rate"),
        ({"kind": "exponential", "rate": 2.0}, "rate"),
        ({"kind": "exponential", "rate": True}, "rate"),
        ({"kind": "uniform", "stride": 0}, "stride"),
        ({"kind": "uniform", "stride": -3}, "stride"),
    ],
)
def test_bad_policy_values_name_the_field(kwargs, field):
    with pytest.raises(ConfigError) as info:
        SharingPolicy(**kwargs)
    assert info.value.field == field
    assert str(info.value).startswith(f"{field}:")


def test_bad_kind_lists_the_valid_kinds():
    with pytest.raises(ConfigError, match="sharing") as info:
        SharingPolicy("broadcast")
    for kind in SHARING_KINDS:
        assert repr(kind) in str(info.value)


def test_bad_horizon_is_rejected():
    with pytest.raises(ConfigError, match="horizon"):
        SharingPolicy("full").indices(0)


# --- messages and the wire format --------------------------------------------------------


def test_make_message_samples_the_plan_and_copies_it():
    plan = line_plan(20)
    msg = make_message(SharingPolicy("exponential"), 4, 17, 3.4, plan, 20)
    assert msg.indices.tolist() == [0, 1, 2, 4, 8, 16]
    assert msg.packages == 6
    np.testing.assert_array_equal(msg.states, plan[[0, 1, 2, 4, 8, 16]])
    plan[:] = 99.0
    assert not np.any(msg.states == 99.0)
    with pytest.raises(ValueError):
        msg.states[0, 0] = 1.0


def test_make_message_checks_the_plan_shape():
    with pytest.raises(DimensionError, match="plan_states"):
        make_message(SharingPolicy("full"), 0, 0, 0.0, np.zeros((20, 3)), 20)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"indices": [0, 2, 1]},
        {"indices": [0, 0]},
        {"indices": [-1, 0]},
        {"states": [[0.0, np.nan], [1.0, 1.0]]},
        {"states": [[0.0, 0.0, 0.0]]},
        {"states": [[0.0], [1.0]]},  # no position: every receiver reads x, y
        {"sender": -1},
        {"sender": 2**16},
        {"step": 2**32},
        {"time": float("inf")},
    ],
)
def test_bad_message_fields_are_rejected(kwargs):
    fields = {"sender": 1, "step": 2, "time": 0.4, "indices": [0, 1], "states": np.zeros((2, 2))}
    with pytest.raises(ValueError):
        PlanMessage(**{**fields, **kwargs})


@settings(max_examples=200)
@given(messages())
def test_round_trip_is_bit_identical(msg):
    data = msg.to_bytes()
    back = PlanMessage.from_bytes(data)
    assert back == msg
    assert back.states.tobytes() == msg.states.tobytes()
    assert back.indices.tolist() == msg.indices.tolist()
    assert (back.sender, back.step, back.time) == (msg.sender, msg.step, msg.time)
    assert len(data) == msg.nbytes == HEADER_SIZE + msg.packages * (2 + 8 * msg.nx)
    assert PlanMessage.from_bytes(bytearray(data)) == msg
    assert PlanMessage.from_bytes(memoryview(data)) == msg


def test_layout_matches_the_documented_table():
    msg = make_message(SharingPolicy("full"), 7, 123, 24.6, line_plan(20), 20)
    data = msg.to_bytes()
    assert msg.nbytes == len(data) == 22 + 21 * 2 + 21 * 3 * 8 == 568
    assert data[:4] == b"SQPM"
    assert struct.unpack_from("<BBHIdH", data, 4) == (1, 3, 7, 123, 24.6, 21)
    assert np.frombuffer(data, "<u2", 21, 22).tolist() == list(range(21))
    states = np.frombuffer(data, "<f8", 63, 22 + 42).reshape(21, 3)
    np.testing.assert_array_equal(states, line_plan(20))


def test_messages_compare_states_bitwise():
    a = PlanMessage(0, 0, 0.0, [0], [[0.0, 1.0]])
    assert a == PlanMessage(0, 0, 0.0, [0], [[0.0, 1.0]])
    assert a != PlanMessage(0, 0, 0.0, [0], [[-0.0, 1.0]])
    assert a != PlanMessage(1, 0, 0.0, [0], [[0.0, 1.0]])
    assert a != PlanMessage(0, 0, 0.0, [1], [[0.0, 1.0]])


def _good_bytes():
    return make_message(SharingPolicy("exponential"), 3, 9, 1.8, line_plan(20), 20).to_bytes()


def _with_header(**changes):
    data = bytearray(_good_bytes())
    fields = dict(
        zip(
            ("magic", "version", "nx", "sender", "step", "time", "count"),
            struct.unpack_from("<4sBBHIdH", data),
            strict=True,
        )
    )
    fields.update(changes)
    struct.pack_into("<4sBBHIdH", data, 0, *fields.values())
    return bytes(data)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"", "truncated"),
        (b"SQPM", "truncated"),
        (_good_bytes()[:-1], "truncated"),
        (_good_bytes() + b"\x00", "trailing"),
        (b"XQPM" + _good_bytes()[4:], "magic"),
        (_with_header(version=2), "version"),
        (_with_header(nx=0), "nx"),
        (_with_header(count=0), "count"),
        (_with_header(count=7), "truncated"),
        (_with_header(nx=2), "trailing"),
    ],
)
def test_malformed_bytes_raise_a_one_line_value_error(data, match):
    with pytest.raises(ValueError, match=match) as info:
        PlanMessage.from_bytes(data)
    assert "\n" not in str(info.value)
    assert str(info.value).startswith("PlanMessage: ")


def test_every_truncation_is_rejected():
    data = _good_bytes()
    for length in range(len(data)):
        with pytest.raises(ValueError, match="truncated"):
            PlanMessage.from_bytes(data[:length])


def test_invalid_contents_are_a_value_error():
    data = bytearray(_good_bytes())
    struct.pack_into("<HH", data, HEADER_SIZE, 5, 1)  # indices 5, 1, ...: not increasing
    with pytest.raises(ValueError, match="indices") as info:
        PlanMessage.from_bytes(bytes(data))
    assert "\n" not in str(info.value)
    data = bytearray(_good_bytes())
    struct.pack_into("<d", data, len(data) - 8, float("nan"))
    with pytest.raises(ValueError, match="finite"):
        PlanMessage.from_bytes(bytes(data))


# --- alignment ------------------------------------------------------------------------


def test_full_plan_one_step_old_skip_shifts_by_one():
    N, k = 20, 10
    n = np.arange(N + 1.0)
    plan = np.stack([n, 2 * n, np.zeros_like(n)], axis=1)
    msg = make_message(SharingPolicy("full"), 1, k - 1, 1.8, plan, N)
    states, valid = align(msg, k, N, interpolate=False)
    assert states.shape == (N + 1, 3) and valid.shape == (N + 1,) and valid.dtype == bool
    np.testing.assert_array_equal(states[:N], plan[1:])
    assert valid[:N].all() and not valid[N]
    np.testing.assert_array_equal(states[N], plan[N])  # filled with the nearest sample

    states_i, valid_i = align(msg, k, N, interpolate=True)
    np.testing.assert_array_equal(states_i, states)  # nothing lies between samples
    np.testing.assert_array_equal(valid_i, valid)  # row N is held, not valid


def test_exponential_skip_marks_only_the_rows_on_samples():
    N, k = 20, 5
    plan = line_plan(N)
    msg = make_message(SharingPolicy("exponential"), 0, k - 1, 0.8, plan, N)
    states, valid = align(msg, k, N, interpolate=False)
    on_sample = [0, 1, 3, 7, 15]  # i = 1, 2, 4, 8, 16 shifted by one
    assert np.flatnonzero(valid).tolist() == on_sample
    np.testing.assert_array_equal(states[on_sample], plan[[1, 2, 4, 8, 16]])
    np.testing.assert_array_equal(states[2], plan[2])  # tie between samples 2 and 4: earlier
    np.testing.assert_array_equal(states[5], plan[4])  # 4 is closer than 8
    np.testing.assert_array_equal(states[6], plan[8])
    np.testing.assert_array_equal(states[16:], np.repeat(plan[[16]], 5, axis=0))


@pytest.mark.parametrize("age", [0, 1, 2, 3])
@pytest.mark.parametrize(("kind", "rate"), [("exponential", 2), ("exponential", 3), ("uniform", 2)])
def test_interpolating_a_straight_line_plan_is_exact(age, kind, rate):
    N, k = 40, 100
    plan = line_plan(N)
    msg = make_message(SharingPolicy(kind, rate=rate, stride=4), 2, k - age, 20.0, plan, N)
    states, valid = align(msg, k, N, interpolate=True)
    last = msg.indices[-1] - age
    assert valid[: last + 1].all() and not valid[last + 1 :].any()
    np.testing.assert_allclose(states[: last + 1], plan[age : last + 1 + age], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(states[last + 1 :], np.repeat(plan[[last + age]], N - last, 0))


def test_interpolated_heading_takes_the_short_turn():
    plan = np.array([[0.0, 0.0, np.pi - 0.1], [1.0, 0.0, 0.0], [2.0, 0.0, -np.pi + 0.1]])
    msg = PlanMessage(0, 3, 0.6, [0, 2], plan[[0, 2]])
    states, valid = align(msg, 3, 2, interpolate=True)
    assert valid.tolist() == [True, True, True]
    assert states[1, 0] == 1.0
    assert abs(wrap_angle(states[1, 2] - np.pi)) < 1e-12  # through pi, not through 0
    assert abs(states[1, 2] - states[0, 2]) < np.pi  # on the earlier sample's branch
    np.testing.assert_array_equal(states[[0, 2]], plan[[0, 2]])


def test_single_integrator_states_are_interpolated_without_heading():
    msg = PlanMessage(0, 0, 0.0, [0, 4], [[0.0, 4.0], [4.0, 0.0]])
    states, valid = align(msg, 0, 4, interpolate=True)
    assert valid.all()
    np.testing.assert_allclose(states, [[0, 4], [1, 3], [2, 2], [3, 1], [4, 0]])


@pytest.mark.parametrize("interpolate", [False, True])
@pytest.mark.parametrize("age", [0, 1, 50])
def test_position_message_is_constant_and_valid(interpolate, age):
    msg = make_message(SharingPolicy("position"), 0, 100 - age, 1.0, line_plan(20), 20)
    assert msg.packages == 1
    states, valid = align(msg, 100, 30, interpolate)
    assert states.shape == (31, 3) and valid.all()
    np.testing.assert_array_equal(states, np.repeat(line_plan(20)[:1], 31, axis=0))


@pytest.mark.parametrize("interpolate", [False, True])
def test_stale_and_early_messages_are_filled_not_valid(interpolate):
    plan = line_plan(10)
    msg = make_message(SharingPolicy("full"), 0, 50, 10.0, plan, 10)
    states, valid = align(msg, 70, 10, interpolate)  # every sample is in the past
    assert not valid.any()
    np.testing.assert_array_equal(states, np.repeat(plan[[10]], 11, axis=0))
    states, valid = align(msg, 47, 10, interpolate)  # the plan starts 3 steps ahead
    assert valid.tolist() == [False] * 3 + [True] * 8
    np.testing.assert_array_equal(states[:3], np.repeat(plan[[0]], 3, axis=0))
    np.testing.assert_array_equal(states[3:], plan[:8])


@settings(max_examples=300)
@given(
    messages(),
    st.integers(-90, 90),
    st.integers(1, 90),
    st.booleans(),
)
def test_alignment_is_finite_and_exact_on_samples(msg, offset, horizon, interpolate):
    k = max(msg.step + offset, 0)
    states, valid = align(msg, k, horizon, interpolate)
    assert states.shape == (horizon + 1, msg.nx) and states.dtype == np.float64
    assert valid.shape == (horizon + 1,) and valid.dtype == bool
    assert np.all(np.isfinite(states))
    if msg.packages == 1 and msg.indices[0] == 0:
        assert valid.all()
        return
    t = msg.indices + msg.step - k
    inside = (t >= 0) & (t <= horizon)
    np.testing.assert_array_equal(states[t[inside]], msg.states[inside])  # bit for bit
    assert valid[t[inside]].all()
    n = np.arange(horizon + 1)
    if interpolate:
        np.testing.assert_array_equal(valid, (n >= t[0]) & (n <= t[-1]))
    else:
        assert valid.sum() == inside.sum()
    lo, hi = msg.states.min(axis=0), msg.states.max(axis=0)
    if msg.nx == 2:  # interpolation stays within the samples' range
        assert np.all(states >= lo - 1e-9 * (1 + abs(lo))) and np.all(
            states <= hi + 1e-9 * (1 + abs(hi))
        )

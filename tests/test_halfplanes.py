import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from linearize import circle_halfplanes, wrap_angle

coord = st.floats(-10, 10, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(px=coord, py=coord, cx=coord, cy=coord, r=st.floats(0.05, 3), qx=coord, qy=coord)
def test_halfplane_is_conservative_and_tangent(px, py, cx, cy, r, qx, qy):
    hp = circle_halfplanes(np.array([px, py]), np.array([cx, cy]), r)
    assert np.isclose(np.linalg.norm(hp.normal), 1.0)
    # the tangent point lies on the circle and on the boundary line
    tangent = np.array([cx, cy]) + r * hp.normal
    assert np.isclose(hp.normal @ tangent, hp.offset)
    # any point in the half-plane is outside the circle (conservative)
    q = np.array([qx, qy])
    if hp.normal @ q >= hp.offset:
        assert np.linalg.norm(q - [cx, cy]) >= r - 1e-9


def test_halfplane_is_the_first_order_distance_constraint():
    p_bar = np.array([1.3, -0.4])
    c = np.array([0.2, 0.1])
    r = 0.7
    hp = circle_halfplanes(p_bar, c, r)
    # g(p) = ||p - c|| - r linearised at p_bar: g(p_bar) + grad . (p - p_bar) >= 0
    grad = (p_bar - c) / np.linalg.norm(p_bar - c)
    for p in np.random.default_rng(1).normal(size=(20, 2)):
        lin = np.linalg.norm(p_bar - c) - r + grad @ (p - p_bar)
        assert np.isclose(lin, hp.normal @ p - hp.offset)


def test_degenerate_point_at_centre_uses_fallback_direction():
    hp = circle_halfplanes(np.zeros((3, 2)), np.zeros((3, 2)), 1.0, np.array([0.0, 2.0]))
    np.testing.assert_allclose(hp.normal, [[0, 1]] * 3)
    assert np.all(np.isfinite(hp.offset))


def test_wrap_angle_range():
    a = np.linspace(-20, 20, 1001)
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    assert wrap_angle(-np.pi) == np.pi

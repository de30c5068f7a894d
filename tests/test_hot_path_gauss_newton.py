"""The polar Gauss–Newton groups written from their factors equal the expanded groups,
bit for bit."""

import numpy as np
import pytest

from linearize import (
    GaussNewtonGroups,
    GaussNewtonTerms,
    PolarInputTerms,
    polar_input_factors,
    polar_input_terms,
    speed_polygon,
    velocity_directions,
)
from linearize.angles import wrap_array
from sqp_formation import ControllerConfig, MPCConfig
from sqp_formation.config import FormationConfig
from sqp_formation.mpc_qp import MPCQuadraticProgram, QPStructure
from sqp_formation.terms.formation import formation_blocks
from sqp_formation.terms.polar import polar_blocks


def random_factors(rng, N: int, last_phi: float | None, weights=(0.7, 1.3, 0.4)):
    w = rng.normal(size=(N, 3))
    w[::4] *= 1e-3  # some stages below the speed floor: held directions
    theta = rng.normal(size=N) * 4.0
    direction, speed = velocity_directions(w, theta, 0.2, 0.05)
    args = (w, theta, direction, speed, 0.3, last_phi, *weights)
    return polar_input_factors(*args), polar_input_terms(*args)


def qp_for(horizon: int, formation_slots: int = 0) -> MPCQuadraticProgram:
    cfg = ControllerConfig(
        mpc=MPCConfig(horizon=horizon),
        formation=FormationConfig(max_neighbours=formation_slots),
    )
    blocks = polar_blocks() + (formation_blocks(formation_slots, 3) if formation_slots else ())
    structure = QPStructure(
        halfplanes={"obstacle": 1, "robot": 2},
        polar=True,
        gauss_newton=blocks,
        formation_slots=formation_slots,
    )
    return MPCQuadraticProgram(cfg, 3, 3, structure)


def formation_terms(rng, F: int, N: int) -> dict[str, GaussNewtonTerms]:
    R = F * N
    return {
        "form_dist": GaussNewtonTerms(rng.normal(size=(R, 2)), rng.normal(size=R), rng.random(R)),
        "form_head": GaussNewtonTerms(np.ones((R, 1)), rng.normal(size=R), rng.random(R)),
        "form_damp": GaussNewtonTerms(
            np.ones((2 * N, 1)), rng.normal(size=2 * N), np.full(2 * N, 300.0)
        ),
    }


def written(qp: MPCQuadraticProgram, terms) -> tuple[np.ndarray, np.ndarray]:
    qp.write_cost(np.array([4.0, 0.0, 0.0]), None, np.zeros(3))
    qp.write_gauss_newton(terms)
    return qp.P.data.copy(), qp.q.copy()


def test_factors_expand_to_the_terms_of_polar_input_terms():
    rng = np.random.default_rng(0)
    for last_phi in (None, 0.4):
        factors, terms = random_factors(rng, 12, last_phi)
        groups = factors.groups()
        assert list(groups) == ["phi", "dv", "dphi"]
        for name, t in terms.items():
            np.testing.assert_array_equal(groups[name].jacobian, t.jacobian)
            np.testing.assert_array_equal(groups[name].constant, t.constant)
            np.testing.assert_array_equal(groups[name].weight, t.weight)
        assert (groups["dphi"].weight[0] == 0.0) == (last_phi is None)


def assert_factored_write_equals_expanded(qp, groups: GaussNewtonGroups) -> None:
    """P and q written from the factors equal, bit for bit, those from the expanded terms."""
    P_factored, q_factored = written(qp, groups)
    P_expanded, q_expanded = written(qp, dict(groups))
    np.testing.assert_array_equal(P_factored, P_expanded)
    np.testing.assert_array_equal(q_factored, q_expanded)


@pytest.mark.parametrize("horizon", [1, 2, 7, 20])
@pytest.mark.parametrize("last_phi", [None, -2.5])
def test_factored_write_equals_expanded_write(horizon, last_phi):
    rng = np.random.default_rng(horizon)
    qp = qp_for(horizon)
    factors, _ = random_factors(rng, horizon, last_phi)
    assert_factored_write_equals_expanded(qp, GaussNewtonGroups(factors))


def test_factored_write_with_formation_terms_equals_expanded_write():
    rng = np.random.default_rng(3)
    N, F = 10, 2
    qp = qp_for(N, formation_slots=F)
    factors, _ = random_factors(rng, N, 0.1)
    groups = GaussNewtonGroups(factors, formation_terms(rng, F, N))
    assert set(groups) == {"phi", "dv", "dphi", "form_dist", "form_head", "form_damp"}
    assert_factored_write_equals_expanded(qp, groups)


def test_changed_weights_are_written_not_the_cached_ones():
    rng = np.random.default_rng(4)
    qp = qp_for(8)
    cases = [((0.7, 1.3, 0.4), 0.2), ((2.0, 0.1, 5.0), 0.2), ((2.0, 0.1, 5.0), None)]
    for weights, last_phi in cases:
        factors, _ = random_factors(rng, 8, last_phi, weights)
        P_factored, q_factored = written(qp, GaussNewtonGroups(factors))
        P_expanded, q_expanded = written(qp, factors.groups())
        np.testing.assert_array_equal(P_factored, P_expanded)
        np.testing.assert_array_equal(q_factored, q_expanded)


def test_missing_groups_contribute_nothing():
    qp = qp_for(6)
    P_none, q_none = written(qp, GaussNewtonGroups())
    P_empty, q_empty = written(qp, {})
    np.testing.assert_array_equal(P_none, qp.P_base)
    np.testing.assert_array_equal(P_empty, qp.P_base)
    np.testing.assert_array_equal(q_none, q_empty)


def test_groups_read_like_a_dict_and_expand_once():
    rng = np.random.default_rng(5)
    factors, _ = random_factors(rng, 5, 0.0)
    other = GaussNewtonTerms(np.ones((3, 1)), np.zeros(3), np.ones(3))
    groups = GaussNewtonGroups(factors, {"form_damp": other})
    assert len(groups) == 4 and "phi" in groups and "form_dist" not in groups
    assert groups["phi"] is groups["phi"]
    assert groups["form_damp"] is other
    assert groups.get("form_dist") is None
    assert list(GaussNewtonGroups(None, {"form_damp": other})) == ["form_damp"]


def test_factored_write_rejects_wrong_constants_shape():
    rng = np.random.default_rng(6)
    qp = qp_for(6)
    factors, _ = random_factors(rng, 6, 0.0)
    bad = PolarInputTerms(factors.factors, factors.constants[:, :5], 1.0, 1.0, 1.0, True)
    with pytest.raises(ValueError, match=r"constants: expected shape \(3, 6\)"):
        written(qp, GaussNewtonGroups(bad))


@pytest.mark.parametrize("sides", [4, 8, 12])
@pytest.mark.parametrize("outer", [False, True])
def test_speed_polygon_normals_are_the_rotated_direction(sides, outer):
    rng = np.random.default_rng(sides)
    psi = rng.uniform(-np.pi, np.pi, 9)
    direction = np.stack([np.cos(psi), np.sin(psi)], axis=-1)
    normals, _ = speed_polygon(direction, 1.0, sides, outer)
    angles = (0.0 if outer else np.pi / sides) + np.arange(sides // 2) * (2 * np.pi / sides)
    c, s = np.cos(angles), np.sin(angles)
    x, y = direction[:, :1], direction[:, 1:]
    np.testing.assert_array_equal(normals[..., 0], x * c - y * s)
    np.testing.assert_array_equal(normals[..., 1], x * s + y * c)


def test_wrap_array_in_place_is_the_formula_bit_for_bit():
    angle = np.random.default_rng(7).normal(size=1000) * 30.0
    expected = np.pi - np.mod(np.pi - angle, 2.0 * np.pi)
    np.testing.assert_array_equal(wrap_array(angle), expected)
    wrap_array(angle, out=angle)
    np.testing.assert_array_equal(angle, expected)

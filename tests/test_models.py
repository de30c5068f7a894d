import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from linearize import PolarKinematics, SingleIntegrator, linearize_dynamics

finite = st.floats(-5.0, 5.0, allow_nan=False)


def numeric_jacobians(model, q, u, h=1e-6):
    f0 = model.step(q, u)
    A = np.zeros((f0.size, q.size))
    B = np.zeros((f0.size, u.size))
    for i in range(q.size):
        dq = np.zeros_like(q)
        dq[i] = h
        A[:, i] = (model.step(q + dq, u) - model.step(q - dq, u)) / (2 * h)
    for i in range(u.size):
        du = np.zeros_like(u)
        du[i] = h
        B[:, i] = (model.step(q, u + du) - model.step(q, u - du)) / (2 * h)
    return A, B


@settings(max_examples=200, deadline=None)
@given(q=arrays(float, 3, elements=finite), u=arrays(float, 3, elements=finite))
def test_polar_jacobians_match_finite_differences(q, u):
    model = PolarKinematics(dt=0.2)
    A, B = model.jacobians(q, u)
    A_num, B_num = numeric_jacobians(model, q, u)
    np.testing.assert_allclose(A, A_num, atol=1e-7)
    np.testing.assert_allclose(B, B_num, atol=1e-7)


@settings(max_examples=50, deadline=None)
@given(q=arrays(float, 2, elements=finite), u=arrays(float, 2, elements=finite))
def test_single_integrator_jacobians_match_finite_differences(q, u):
    model = SingleIntegrator(dt=0.2)
    A, B = model.jacobians(q, u)
    A_num, B_num = numeric_jacobians(model, q, u)
    np.testing.assert_allclose(A, A_num, atol=1e-7)
    np.testing.assert_allclose(B, B_num, atol=1e-7)


def test_polar_step_is_equation_4_5():
    model = PolarKinematics(dt=0.2)
    q = np.array([1.0, 2.0, 0.3])
    u = np.array([0.5, 0.4, -0.2])
    expected = q + 0.2 * np.array([0.5 * np.cos(0.7), 0.5 * np.sin(0.7), -0.2])
    np.testing.assert_allclose(model.step(q, u), expected, atol=1e-15)


def test_speed_floor_keeps_phi_column_alive_at_rest():
    model = PolarKinematics(dt=0.2)
    q, u = np.zeros(3), np.zeros(3)
    _, B_exact = model.jacobians(q, u)
    _, B_floor = model.jacobians(q, u, speed_floor=0.1)
    assert np.allclose(B_exact[:, 1], 0.0)  # the singularity
    np.testing.assert_allclose(B_floor[:, 1], [0.0, 0.2 * 0.1, 0.0])
    # above the floor the Jacobian is exact
    u = np.array([0.5, 0.1, 0.0])
    np.testing.assert_array_equal(model.jacobians(q, u, 0.1)[1], model.jacobians(q, u)[1])


def test_affine_model_is_exact_at_the_linearisation_point():
    rng = np.random.default_rng(0)
    model = PolarKinematics(dt=0.2)
    X = rng.normal(size=(20, 3))
    U = rng.normal(size=(20, 3))
    aff = linearize_dynamics(model, X, U)
    predicted = np.einsum("nij,nj->ni", aff.A, X) + np.einsum("nij,nj->ni", aff.B, U) + aff.c
    np.testing.assert_allclose(predicted, model.step(X, U), atol=1e-12)

"""Affine (first-order) model of the dynamics around a trajectory."""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AffineDynamics:
    """q[n+1] ~= A[n] q[n] + B[n] u[n] + c[n] for n = 0..N-1.

    Attributes
    ----------
    A : (N, nx, nx) state Jacobians df/dq
    B : (N, nx, nu) input Jacobians df/du
    c : (N, nx) constants, so that the model is exact at the linearisation point
    """

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray


def linearize_dynamics(
    model, states: np.ndarray, inputs: np.ndarray, speed_floor: float = 0.0
) -> AffineDynamics:
    """Linearise ``model`` around (states[n], inputs[n]) for every stage at once.

    Parameters
    ----------
    model : PolarKinematics or SingleIntegrator
    states : (N, nx) linearisation states q_bar[0..N-1]
    inputs : (N, nu) linearisation inputs u_bar[0..N-1]
    speed_floor : float
        See ``PolarKinematics.jacobians``.

    Returns
    -------
    AffineDynamics whose value at the linearisation point equals f exactly:
    c = f(q_bar, u_bar) - A q_bar - B u_bar.
    """
    A, B = model.jacobians(states, inputs, speed_floor)
    f = model.step(states, inputs)
    c = f - np.einsum("nij,nj->ni", A, states) - np.einsum("nij,nj->ni", B, inputs)
    return AffineDynamics(A=A, B=B, c=c)

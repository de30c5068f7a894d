"""The NLP's initial guess: the previous plan shifted one step, untangled at rest.

The guess is the previous solution shifted one step and started at the measured state
(the convex controller's linearisation point); on the first step the robot holds still.
At v = 0 the polar model loses its phi column (eq. 4.5 is singular at rest), and holding
still with a direction that does not descend (e.g. at right angles to the goal) is a KKT
point SLSQP would stop at; so where the guess's speed is below ``speed_floor`` and its
direction is more than 60 degrees off the steepest descent of the cost-to-go, its phi is
turned onto that descent (the direction the convex controller's QP, linear in the world
velocity, is free to choose).
"""

import numpy as np

from linearize.angles import wrap_angle
from sqp_formation.truth import Cost, cost_terms


def shifted_guess(
    state: np.ndarray,
    plan: tuple[np.ndarray, np.ndarray] | None,
    horizon: int,
    nu: int,
    last_phi: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The previous plan shifted one step and started at ``state``; hold still if none.

    Parameters
    ----------
    state : (nx,) measured state
    plan : the previous plan's states (N+1, nx) and model inputs (N, nu), or None to hold
        still (the first step, and the recovery solve)
    horizon : N
    nu : input dimension
    last_phi : polar model: the last command's phi, kept while holding still; None for
        the single integrator

    Returns
    -------
    (states (N+1, nx), inputs (N, nu)).
    """
    if plan is None:
        X = np.tile(state, (horizon + 1, 1))
        U = np.zeros((horizon, nu))
        if last_phi is not None:
            U[:, 1] = last_phi
        return X, U
    states, inputs = plan
    X = np.concatenate([states[1:], states[-1:]])
    U = np.concatenate([inputs[1:], inputs[-1:]])
    X[0] = state
    return X, U


def untangle_rest(cost: Cost, X: np.ndarray, U: np.ndarray, speed_floor: float) -> np.ndarray:
    """Point phi along the cost-to-go's steepest descent where the guess is (nearly) at
    rest and its direction is not within 60 degrees of it.

    ``pull`` (N, 2) is -sum_{m > n} dJ/dp_m, the descent direction of moving at step n.

    Parameters
    ----------
    cost : the step's true cost (``truth.make_cost``); single integrator: U is returned
    X : (N+1, nx) the guess's states
    U : (N, nu) its inputs (v, phi, omega)
    speed_floor : below this speed (m/s) a stage counts as at rest

    Returns
    -------
    The inputs (N, nu), a copy where phi was turned.
    """
    if not cost.polar:
        return U
    slow = U[:, 0] < speed_floor
    if not slow.any():
        return U
    _, dX, _ = cost_terms(cost, X, U)
    pull = -np.cumsum(dX[:0:-1, :2], axis=0)[::-1]
    size = np.hypot(pull[:, 0], pull[:, 1])
    psi = X[:-1, 2] + U[:, 1]
    along = np.cos(psi) * pull[:, 0] + np.sin(psi) * pull[:, 1]
    turn = slow & (size > 1e-9) & (along < 0.5 * size)
    if not turn.any():
        return U
    U = U.copy()
    U[turn, 1] = wrap_angle(np.arctan2(pull[turn, 1], pull[turn, 0]) - X[:-1, 2][turn])
    return U


__all__ = ["shifted_guess", "untangle_rest"]

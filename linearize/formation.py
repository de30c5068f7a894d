"""Gauss–Newton terms of the formation cost (thesis eq. 4.14).

S0 (||p_i - p_j|| - d_ij)^2 is linearised in my position p_i around my linearisation
point, with the neighbour's (shared, time-aligned) position p_j held fixed; the heading
term S1 (theta_i - theta_j)^2 is already quadratic once the error is wrapped.
"""

import numpy as np

from linearize.angles import wrap_angle
from linearize.gauss_newton import GaussNewtonTerms


def distance_terms(
    mine: np.ndarray, theirs: np.ndarray, desired: np.ndarray, weight: np.ndarray
) -> GaussNewtonTerms:
    """Gauss–Newton terms of weight * (||p - theirs|| - desired)^2 in p = (x, y).

    Parameters
    ----------
    mine : (R, 2) my linearisation positions p_bar (m)
    theirs : (R, 2) the neighbour's positions at the same times (m)
    desired : (R,) desired distances d_ij (m)
    weight : (R,) weights S0 (0 for unused rows)

    Returns
    -------
    GaussNewtonTerms over (x, y): r ~= J p + d with J = (p_bar - theirs) / ||.||, the unit
    vector from the neighbour, and d = ||p_bar - theirs|| - desired - J p_bar. Where the
    two positions coincide the direction is undefined and the row's weight is zeroed.
    """
    diff = np.asarray(mine, dtype=float) - np.asarray(theirs, dtype=float)
    dist = np.hypot(diff[:, 0], diff[:, 1])
    weight = np.where(dist > 1e-6, weight, 0.0)
    J = diff / np.maximum(dist, 1e-6)[:, None]
    constant = dist - desired - (J[:, 0] * mine[:, 0] + J[:, 1] * mine[:, 1])
    return GaussNewtonTerms(J, constant, weight)


def heading_terms(mine: np.ndarray, theirs: np.ndarray, weight: np.ndarray) -> GaussNewtonTerms:
    """Terms of weight * wrap(theta - theirs)^2 in theta, exact near the linearisation.

    The wrapped error is theta - t with t = theta_bar - wrap(theta_bar - theirs), the
    neighbour's heading on the branch nearest my linearisation heading theta_bar.

    Parameters
    ----------
    mine : (R,) my linearisation headings theta_bar (rad)
    theirs : (R,) the neighbours' headings at the same steps (rad)
    weight : (R,) S1 per row (eq. 4.14)
    """
    target = mine - wrap_angle(mine - theirs)
    return GaussNewtonTerms(np.ones((mine.shape[0], 1)), -target, np.asarray(weight, float))

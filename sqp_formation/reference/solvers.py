"""The NLP solvers the reference can call, behind one signature, with their status maps.

``slsqp``: ``scipy.optimize.minimize(method="SLSQP")``. Its exit mode maps to a
``SolveStatus``: 0 -> SOLVED, 9 -> MAX_ITER, 4 ("inequality constraints incompatible")
-> PRIMAL_INFEASIBLE, 8 ("positive directional derivative for linesearch") -> ``STALLED``
(decided by the residual check, ``solve.solve_nlp``), anything else -> NUMERICAL_ERROR.
``ipopt``: ``cyipopt.minimize_ipopt`` (optional, not a dependency; its return codes map
alike).
"""

from collections.abc import Callable

import numpy as np
from scipy.optimize import minimize

from sqp_formation.errors import ConfigError
from sqp_formation.status import SolveStatus

STALLED = object()
"""SLSQP's exit mode 8: at its accuracy limit or at a local infeasibility."""

_SLSQP_STATUS = {
    0: SolveStatus.SOLVED,
    4: SolveStatus.PRIMAL_INFEASIBLE,  # inequality constraints incompatible
    9: SolveStatus.MAX_ITER,
}
_IPOPT_STATUS = {
    0: SolveStatus.SOLVED,
    1: SolveStatus.SOLVED_INACCURATE,  # solved to acceptable level
    2: SolveStatus.PRIMAL_INFEASIBLE,  # converged to a point of local infeasibility
    -1: SolveStatus.MAX_ITER,
    -4: SolveStatus.TIME_LIMIT,
    -5: SolveStatus.TIME_LIMIT,
}


def run_slsqp(objective, gradient, z0, bounds, constraints, maxiter: int, ftol: float):
    """SLSQP from ``z0`` -> (scipy's result, the mapped ``SolveStatus`` or ``STALLED``).

    Parameters
    ----------
    objective, gradient : f(z) -> float and its (n,) gradient
    z0 : (n,) initial guess
    bounds : n pairs (lower, upper), None where unbounded
    constraints : scipy's constraint dicts (``type``, ``fun``, ``jac``)
    maxiter : iteration limit
    ftol : SLSQP's (absolute) accuracy goal on the objective
    """
    res = minimize(
        objective,
        z0,
        jac=gradient,
        method="SLSQP",
        bounds=bounds,
        constraints=constraints,
        options={"maxiter": maxiter, "ftol": ftol},
    )
    if int(res.status) == 8:  # positive directional derivative for linesearch
        return res, STALLED
    return res, _SLSQP_STATUS.get(int(res.status), SolveStatus.NUMERICAL_ERROR)


def run_ipopt(objective, gradient, z0, bounds, constraints, maxiter: int, ftol: float):
    """IPOPT (cyipopt) from ``z0`` -> (its result, the mapped ``SolveStatus``).

    Parameters
    ----------
    objective, gradient : f(z) -> float and its (n,) gradient
    z0 : (n,) initial guess
    bounds : n pairs (lower, upper), None where unbounded
    constraints : scipy-style constraint dicts (``type``, ``fun``, ``jac``)
    maxiter : iteration limit (``max_iter``)
    ftol : IPOPT's ``tol``
    """
    from cyipopt import minimize_ipopt

    res = minimize_ipopt(
        objective,
        z0,
        jac=gradient,
        bounds=bounds,
        constraints=constraints,
        tol=ftol,
        options={"max_iter": maxiter, "print_level": 0, "sb": "yes"},
    )
    return res, _IPOPT_STATUS.get(int(res.status), SolveStatus.NUMERICAL_ERROR)


ADAPTERS: dict[str, Callable] = {"slsqp": run_slsqp, "ipopt": run_ipopt}
"""Solver name -> adapter."""


def check_solver(name: str) -> Callable:
    """The adapter of solver ``name``; ConfigError when unknown or not installed.

    Parameters
    ----------
    name : ``"slsqp"`` or ``"ipopt"`` (needs cyipopt)
    """
    if name not in ADAPTERS:
        raise ConfigError("solver", f"must be one of {tuple(ADAPTERS)}, got {name!r}")
    if name == "ipopt":
        try:
            import cyipopt  # noqa: F401
        except ImportError:
            raise ConfigError("solver", "'ipopt' needs cyipopt, which is not installed") from None
    return ADAPTERS[name]


def finite_bounds(lower: np.ndarray, upper: np.ndarray) -> list[tuple]:
    """Variable bounds as scipy's pairs, None where infinite.

    Parameters
    ----------
    lower, upper : (n,) bounds, +-inf where free
    """
    return [
        (None if not np.isfinite(lo) else lo, None if not np.isfinite(hi) else hi)
        for lo, hi in zip(lower, upper, strict=True)
    ]


__all__ = ["ADAPTERS", "STALLED", "check_solver", "finite_bounds", "run_ipopt", "run_slsqp"]

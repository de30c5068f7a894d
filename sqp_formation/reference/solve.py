"""One NLP solve: scaling, thread limits, the solver call and the acceptance check.

SLSQP's ``ftol`` is absolute, so the objective is divided by max(1, its value at the
initial guess), which makes ``ftol`` relative. A point SLSQP's line search stalled at
(``solvers.STALLED``) is SOLVED_INACCURATE if it passes the residual check (typically at
the optimum when the plan ends at rest; NUMERICAL_ERROR instead when ``accept_stalled``
is False) and PRIMAL_INFEASIBLE if it does not; a solution whose largest violation of the
NLP's constraints (dynamics, rows with their slacks, bounds) exceeds
``SolverConfig.residual_tolerance`` is RESIDUAL_CHECK_FAILED; a non-finite or huge one is
NUMERICAL_ERROR, and so is a solver that raises ValueError, FloatingPointError or
LinAlgError; one that raises anything else is SOLVER_ERROR (a failed solve, not a crashed
loop). The BLAS libraries run with ``blas_threads`` threads during the solve
(``threadpoolctl``; restored after): SLSQP's dense linear algebra on a few hundred rows is
many times slower with competing BLAS threads on a small machine.
"""

import time
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cache

import numpy as np
from threadpoolctl import ThreadpoolController

from sqp_formation.config import SolverConfig
from sqp_formation.errors import ConfigError
from sqp_formation.status import SolveStatus

from .nlp import NLP
from .solvers import STALLED, check_solver, finite_bounds


@dataclass(frozen=True)
class NLPSettings:
    """How the reference solves its NLP.

    Attributes
    ----------
    solver : ``"slsqp"`` (scipy) or ``"ipopt"`` (needs cyipopt, which is optional)
    maxiter : iteration limit of the NLP solver
    ftol : SLSQP's accuracy goal, relative to the initial guess's cost (ipopt: ``tol``)
    blas_threads : threads the BLAS libraries may use during a solve (restored after);
        None leaves them alone
    accept_stalled : use a point SLSQP's line search stalled at (exit mode 8) when it
        passes the residual check, as SOLVED_INACCURATE; False treats it as NUMERICAL_ERROR
    """

    solver: str = "slsqp"
    maxiter: int = 300
    ftol: float = 1e-9
    blas_threads: int | None = 1
    accept_stalled: bool = True

    def __post_init__(self):
        check_solver(self.solver)
        if not (isinstance(self.maxiter, int) and self.maxiter >= 1):
            raise ConfigError("maxiter", f"must be a positive integer, got {self.maxiter!r}")
        if not (np.isfinite(self.ftol) and self.ftol > 0):
            raise ConfigError("ftol", f"must be positive, got {self.ftol!r}")
        object.__setattr__(self, "ftol", float(self.ftol))
        threads = self.blas_threads
        if threads is not None and not (isinstance(threads, int) and threads >= 1):
            raise ConfigError("blas_threads", f"must be None or >= 1, got {threads!r}")


@dataclass(frozen=True)
class NLPSolution:
    """One NLP solve's outcome.

    Attributes
    ----------
    status : SolveStatus after the acceptance check
    z : (n,) the solver's point, or None when it failed before giving one
    iterations : the solver's iterations
    solver_time : wall time inside the solver (s)
    """

    status: SolveStatus
    z: np.ndarray | None
    iterations: int
    solver_time: float


@cache
def _blas() -> ThreadpoolController:
    """The BLAS libraries loaded (numpy's and scipy's OpenBLAS), found once: a fresh scan
    costs about 3.7 ms per solve, a limit on the found ones 0.06 ms."""
    return ThreadpoolController().select(user_api="blas")


@contextmanager
def blas_threads(count: int | None):
    """Limit the BLAS libraries to ``count`` threads inside the block (no-op for None).

    Parameters
    ----------
    count : threads, or None to leave them alone
    """
    if count is None:
        yield
        return
    with _blas().limit(limits=count):
        yield


def solve_nlp(
    nlp: NLP, z0: np.ndarray, settings: NLPSettings, solver_config: SolverConfig
) -> NLPSolution:
    """Solve ``nlp`` from ``z0`` and check the answer.

    Parameters
    ----------
    nlp : the step's NLP (a transcription)
    z0 : (n,) initial guess (``nlp.pack``)
    settings : the solver, its limits and the thread count
    solver_config : ``residual_tolerance`` and ``max_abs_value`` of the acceptance check
    """
    # ftol is absolute in SLSQP: make it relative to the initial guess's cost
    scale = 1.0 / max(1.0, abs(nlp.objective(z0)))

    def objective(z):
        return scale * nlp.objective(z)

    def gradient(z):
        return scale * nlp.gradient(z)

    constraints = []
    if nlp.nX:
        constraints.append({"type": "eq", "fun": nlp.dynamics, "jac": nlp.dynamics_jacobian})
    if nlp.m:
        constraints.append(
            {"type": "ineq", "fun": nlp.inequalities, "jac": nlp.inequality_jacobian}
        )
    bounds = finite_bounds(nlp.lower, nlp.upper)
    run = check_solver(settings.solver)
    t0 = time.perf_counter()
    try:
        with blas_threads(settings.blas_threads):
            res, status = run(
                objective, gradient, z0, bounds, constraints, settings.maxiter, settings.ftol
            )
    except (ValueError, FloatingPointError, np.linalg.LinAlgError):
        return NLPSolution(SolveStatus.NUMERICAL_ERROR, None, 0, time.perf_counter() - t0)
    except Exception:  # a solver that raises is a failed solve, not a crashed loop
        return NLPSolution(SolveStatus.SOLVER_ERROR, None, 0, time.perf_counter() - t0)
    elapsed = time.perf_counter() - t0
    z = np.asarray(res.x, dtype=float)
    iterations = int(getattr(res, "nit", 0) or 0)
    if not np.all(np.isfinite(z)) or np.max(np.abs(z)) > solver_config.max_abs_value:
        return NLPSolution(SolveStatus.NUMERICAL_ERROR, None, iterations, elapsed)
    violation = nlp.violation(z)
    tolerance = solver_config.residual_tolerance
    if status is STALLED:  # at the accuracy limit, or at a local infeasibility
        if violation > tolerance:
            status = SolveStatus.PRIMAL_INFEASIBLE
        elif settings.accept_stalled:
            status = SolveStatus.SOLVED_INACCURATE
        else:
            status = SolveStatus.NUMERICAL_ERROR
    elif status.usable and violation > tolerance:
        status = SolveStatus.RESIDUAL_CHECK_FAILED
    return NLPSolution(status, z, iterations, elapsed)


__all__ = ["NLPSettings", "NLPSolution", "blas_threads", "solve_nlp"]

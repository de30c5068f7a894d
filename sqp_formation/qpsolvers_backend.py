"""Any QP solver that qpsolvers offers, behind the back-end interface of ``OSQPBackend``.

This is the comparison path, not the fast one: each solve converts the fixed-pattern QP
(l <= A z <= u) to qpsolvers' form (equalities A_eq z = b, inequalities G z <= h) and the
solver sets itself up anew, without warm start. The solution then goes through the same
acceptance test as OSQP's (``osqp_backend.check_solution``).
"""

import contextlib
import importlib.util
import signal
import time

import numpy as np
import scipy.sparse as sp

from sqp_formation import sigint
from sqp_formation.config import SolverConfig
from sqp_formation.errors import ConfigError
from sqp_formation.mpc_qp import INF, MPCQuadraticProgram
from sqp_formation.osqp_backend import check_solution
from sqp_formation.status import SolveStatus

PIQP_BACKENDS = ("piqp", "osqp+piqp")
"""Our back-ends built on PIQP (``piqp_backend``, ``handover_backend``)."""

LIMIT_OPTIONS = {
    "clarabel": ("max_iter", "time_limit"),
    "highs": ("qp_iteration_limit", "time_limit"),
    "scs": ("max_iters", "time_limit_secs"),
}
"""Per qpsolvers solver: its option names for ``SolverConfig.max_iter`` and
``SolverConfig.time_limit`` (s), which qpsolvers forwards to it. Without them SCS runs to
its own 100000 iterations and HiGHS's QP solver has no limit at all: a single QP could take
tens of seconds, or never return (Clarabel's own limit is 200 iterations). A solver not
listed gets neither; ``"osqp"`` is always the native back-end."""


_CLARABEL_STATUS = {
    "Solved": SolveStatus.SOLVED,
    "AlmostSolved": SolveStatus.SOLVED_INACCURATE,
    "PrimalInfeasible": SolveStatus.PRIMAL_INFEASIBLE,
    "AlmostPrimalInfeasible": SolveStatus.PRIMAL_INFEASIBLE,
    "DualInfeasible": SolveStatus.DUAL_INFEASIBLE,
    "AlmostDualInfeasible": SolveStatus.DUAL_INFEASIBLE,
    "MaxIterations": SolveStatus.MAX_ITER,
    "MaxTime": SolveStatus.TIME_LIMIT,
    "NumericalError": SolveStatus.NUMERICAL_ERROR,
    "InsufficientProgress": SolveStatus.NUMERICAL_ERROR,
}
"""Clarabel's ``SolverStatus`` names -> SolveStatus (``Unsolved``, ``CallbackTerminated``
and any other name: ``UNSOLVED``); the "almost" statuses as OSQP's inaccurate ones."""

_SCS_STATUS = {
    -5: SolveStatus.INTERRUPTED,  # its SIGINT handler took a Ctrl-C
    1: SolveStatus.SOLVED,
    2: SolveStatus.SOLVED_INACCURATE,
    -1: SolveStatus.DUAL_INFEASIBLE,  # unbounded
    -2: SolveStatus.PRIMAL_INFEASIBLE,
    -6: SolveStatus.DUAL_INFEASIBLE,  # unbounded, inaccurate
    -7: SolveStatus.PRIMAL_INFEASIBLE,  # infeasible, inaccurate
}
"""SCS's ``status_val`` -> SolveStatus (the others: ``UNSOLVED``)."""


def solution_status(solver: str, solution) -> SolveStatus:
    """The status of a ``qpsolvers.Solution`` from ``solver``: its own verdict where it
    reports one (Clarabel's ``SolverStatus``, SCS's ``status_val``), else ``SOLVED`` when
    qpsolvers found a solution and ``UNSOLVED`` when not.

    Parameters
    ----------
    solver : the qpsolvers name of the solver
    solution : its ``qpsolvers.Solution``, or None (it raised)
    """
    if solution is None:
        return SolveStatus.UNSOLVED
    extras = getattr(solution, "extras", None) or {}
    if solver == "clarabel" and "status" in extras:
        return _CLARABEL_STATUS.get(str(extras["status"]), SolveStatus.UNSOLVED)
    if solver == "scs" and "status_val" in extras:
        return _SCS_STATUS.get(int(extras["status_val"]), SolveStatus.UNSOLVED)
    return SolveStatus.SOLVED if solution.found else SolveStatus.UNSOLVED


def _interrupt_within(err: BaseException) -> bool:
    """Whether ``err`` was raised because of a KeyboardInterrupt (in its chain of causes).

    qpsolvers' Clarabel wrapper turns any exception of the solver's set-up, Ctrl-C
    included, into a ``ProblemError``; most of a from-scratch Clarabel solve is that set-up,
    so without this a Ctrl-C during it would be a failed solve and the program would go on.
    """
    seen, todo = set(), [err]
    while todo:
        err = todo.pop()
        if err is None or id(err) in seen:
            continue
        if isinstance(err, KeyboardInterrupt):
            return True
        seen.add(id(err))
        todo += [err.__cause__, err.__context__]
    return False


def piqp_installed() -> bool:
    """Whether PIQP (the ``[solvers]`` extra) can be imported."""
    return importlib.util.find_spec("piqp") is not None


def installed_solvers() -> list[str]:
    """Names of the QP back-ends installed: our native ``osqp``; ``piqp`` and
    ``osqp+piqp`` when PIQP is installed; every solver qpsolvers finds, when qpsolvers is
    (both are the ``[solvers]`` extra)."""
    names = {"osqp", *PIQP_BACKENDS} if piqp_installed() else {"osqp"}
    try:
        # qpsolvers imports every solver it finds; threads they start then inherit the
        # block and never take a Ctrl-C (sqp_formation.sigint)
        with sigint.held():
            import qpsolvers
    except ImportError:
        return sorted(names)
    return sorted(names | set(qpsolvers.available_solvers))


def check_solver_name(name: str) -> str:
    """``name`` if installed, else a ConfigError listing the installed solvers."""
    if name not in installed_solvers():
        raise ConfigError(
            "solver",
            f"unknown or not installed: {name!r} (installed: {', '.join(installed_solvers())})",
        )
    return name


class QpsolversBackend:
    """Solve the QP with ``qpsolvers.solve_problem(..., solver=name)``.

    Parameters
    ----------
    qp : the fixed-pattern QP whose buffers are read at every solve
    settings : Clarabel gets tolerances (``eps_abs``, at most 1e-6); the solvers of
        ``LIMIT_OPTIONS`` get ``max_iter`` as their iteration limit and a nonzero
        ``time_limit`` as their time limit
    solver : a name from ``qpsolvers.available_solvers``
    """

    def __init__(self, qp: MPCQuadraticProgram, settings: SolverConfig, solver: str):
        self.name = check_solver_name(solver)  # before the import: qpsolvers may be absent
        import qpsolvers

        self._qpsolvers = qpsolvers
        self.qp = qp
        self.settings = settings
        self._options = {}
        if solver == "clarabel":
            eps = min(settings.eps_abs, 1e-6)
            self._options = {"tol_gap_abs": eps, "tol_gap_rel": eps, "tol_feas": eps}
        if solver in LIMIT_OPTIONS:
            iterations, seconds = LIMIT_OPTIONS[solver]
            self._options[iterations] = settings.max_iter
            if settings.time_limit > 0:
                self._options[seconds] = settings.time_limit

    def _problem(self):
        qp = self.qp
        P = qp.P + sp.triu(qp.P, 1).T  # full symmetric Hessian from OSQP's upper triangle
        A, lo, hi = qp.A, qp.l, qp.u
        eq = (hi - lo) <= 1e-12
        upper = ~eq & (hi < INF)
        lower = ~eq & (lo > -INF)
        G = sp.vstack([A[upper], -A[lower]]).tocsc()
        h = np.concatenate([hi[upper], -lo[lower]])
        return self._qpsolvers.Problem(
            sp.csc_matrix(P), qp.q.copy(), G, h, A[eq].tocsc(), hi[eq].copy()
        )

    def solve(self, warm_x, warm_y, hessian_changed: bool):
        """Solve from scratch and check the solution like OSQP's.

        Parameters
        ----------
        warm_x, warm_y : ignored (no warm start here); the arguments of
            ``OSQPBackend.solve``
        hessian_changed : ignored: every solve sets the solver up anew

        Returns
        -------
        The ``check_solution`` result, as ``OSQPBackend.solve`` returns it.
        """
        problem = self._problem()
        # a solver bounded by our limits solves with SIGINT held, as OSQP does: SCS's own
        # handler would take a press and end the solve "interrupted", which qpsolvers
        # returns as no solution; held, the press reaches Python as the solve ends. An
        # unbounded solver is left interruptible.
        hold = sigint.held() if self.name in LIMIT_OPTIONS else contextlib.nullcontext()
        t0 = time.perf_counter()
        try:
            with hold:
                solution = self._qpsolvers.solve_problem(problem, solver=self.name, **self._options)
        except Exception as err:  # a back-end failure is a status, not a crash
            if _interrupt_within(err):
                raise KeyboardInterrupt from None
            solution = None
        wall = time.perf_counter() - t0
        status = solution_status(self.name, solution)
        if status is SolveStatus.INTERRUPTED:  # a press its own handler took: the program's
            signal.raise_signal(signal.SIGINT)
        if not status.usable or solution.x is None:
            x = np.full(self.qp.n, np.nan)
        else:
            x = np.asarray(solution.x, dtype=float)
        return check_solution(self.qp, self.settings, x, np.zeros(self.qp.m), status, 0, wall, wall)

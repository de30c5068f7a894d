"""OSQP (1.x) behind a value-only update interface, with our own acceptance check.

OSQP returns a solution vector whatever its status (finite garbage on an infeasible
problem), so a solution is used only when the status says solved *and* its constraint
residual, recomputed here, is small. Status numbers differ between OSQP releases; they are
compared through the named constants of ``osqp.SolverStatus`` only. A QP with a bound OSQP
refuses (l > u in a row: a lower bound past OSQP's infinity) or a NaN bound is not sent: the
solve is a ``NUMERICAL_ERROR`` at once, and OSQP prints nothing.
"""

import math
import signal
import time
from dataclasses import dataclass

import numpy as np
import osqp

from sqp_formation import _compiled, sigint
from sqp_formation.config import SolverConfig
from sqp_formation.errors import DimensionError
from sqp_formation.mpc_qp import INF, MPCQuadraticProgram
from sqp_formation.records import fast_init
from sqp_formation.status import SolveStatus

_S = osqp.SolverStatus
_SOLVED = int(_S.OSQP_SOLVED)
_INTERRUPTED = int(_S.OSQP_SIGINT)
_STATUS = {
    _S.OSQP_SOLVED: SolveStatus.SOLVED,
    _S.OSQP_SOLVED_INACCURATE: SolveStatus.SOLVED_INACCURATE,
    _S.OSQP_PRIMAL_INFEASIBLE: SolveStatus.PRIMAL_INFEASIBLE,
    _S.OSQP_PRIMAL_INFEASIBLE_INACCURATE: SolveStatus.PRIMAL_INFEASIBLE,
    _S.OSQP_DUAL_INFEASIBLE: SolveStatus.DUAL_INFEASIBLE,
    _S.OSQP_DUAL_INFEASIBLE_INACCURATE: SolveStatus.DUAL_INFEASIBLE,
    _S.OSQP_MAX_ITER_REACHED: SolveStatus.MAX_ITER,
    _S.OSQP_TIME_LIMIT_REACHED: SolveStatus.TIME_LIMIT,
    _S.OSQP_NON_CVX: SolveStatus.NON_CONVEX,
    _S.OSQP_SIGINT: SolveStatus.INTERRUPTED,
    _S.OSQP_UNSOLVED: SolveStatus.UNSOLVED,
}


_STATUS_BY_VALUE = {int(osqp_status): ours for osqp_status, ours in _STATUS.items()}


def map_status(status_val: int) -> SolveStatus:
    """OSQP's integer status -> SolveStatus (unknown values are UNSOLVED).

    Parameters
    ----------
    status_val : OSQP's ``info.status_val``
    """
    return _STATUS_BY_VALUE.get(int(status_val), SolveStatus.UNSOLVED)


@fast_init
@dataclass(frozen=True)
class QPSolution:
    """One solve's outcome.

    Attributes
    ----------
    status : SolveStatus after our checks
    x, y : primal (n,) and dual (m,) vectors (meaningful only when ``status.usable``)
    iterations : ADMM iterations
    solver_time : wall time inside the solver library's calls (value update with its
        numeric refactorisation, warm start, solve), seconds
    solve_time : the solver's self-reported time (OSQP's info.run_time: update + solve),
        seconds; a little below ``solver_time``, as it leaves out its own bookkeeping
    primal_residual : ||max(l - Az, Az - u, 0)||_inf recomputed here
    """

    status: SolveStatus
    x: np.ndarray
    y: np.ndarray
    iterations: int
    solver_time: float
    solve_time: float
    primal_residual: float


class OSQPBackend:
    """Set up once from the QP's fixed structure; each ``solve`` sends values only.

    Parameters
    ----------
    qp : the QP whose pattern is fixed; its value buffers are read at each ``solve``
    settings : tolerances, iteration and time limits, polishing, refinement
    """

    name = "osqp"

    def __init__(self, qp: MPCQuadraticProgram, settings: SolverConfig):
        self.qp = qp
        self.settings = settings
        self._nnz_P, self._nnz_A = qp.P.nnz, qp.A.nnz
        self._zeros_m = np.zeros(qp.m)
        self._ordered = np.empty(qp.m, dtype=bool)  # l <= u, row by row (``_refused``)
        self._solver = osqp.OSQP()
        self._solver.setup(
            P=qp.P,
            q=qp.q,
            A=qp.A,
            l=qp.l,
            u=qp.u,
            verbose=False,
            eps_abs=settings.eps_abs,
            eps_rel=settings.eps_rel,
            max_iter=settings.max_iter,
            polishing=settings.polish,
            adaptive_rho=settings.adaptive_rho,
            scaling=settings.scaling,
            check_termination=settings.check_termination,
            rho=settings.rho,
            warm_starting=True,
            **({"time_limit": settings.time_limit} if settings.time_limit > 0 else {}),
        )
        # the compiled solver behind osqp.OSQP (a private API, see _compiled); None -> the
        # public methods
        self._ext = _compiled.osqp_extension(self._solver)
        self._first_check = int(self._solver.settings.check_termination)
        refine_check = settings.refine_check_termination
        self._refine_check = self._first_check if refine_check is None else refine_check
        self._refine = 0 < settings.refine_eps_rel < settings.eps_rel
        if float(self._solver.constant("OSQP_INFTY")) != INF:
            self._ext = None  # bounds would need clipping: use the public interface

    def solve(self, warm_x: np.ndarray, warm_y: np.ndarray | None, hessian_changed: bool):
        """Send the QP's current values, warm-start, solve and check.

        Parameters
        ----------
        warm_x : (n,) primal warm start
        warm_y : (m,) dual warm start, or None for zeros
        hessian_changed : also send P's values (formation terms rewrite them)
        """
        qp = self.qp
        if qp.A.data.shape != (self._nnz_A,) or qp.P.data.shape != (self._nnz_P,):
            raise DimensionError("QP value buffers no longer match the pattern given to setup")
        if self._refused(qp):  # not sent: a failed solve, without OSQP's printed error
            status = SolveStatus.NUMERICAL_ERROR
            return check_solution(qp, self.settings, None, None, status, 0, 0.0, 0.0)
        warm_y = self._zeros_m if warm_y is None else warm_y
        ext = self._ext
        t0 = time.perf_counter()
        if ext is None:  # the public interface (slower: copies and a derivative cache)
            if hessian_changed:
                self._solver.update(q=qp.q, l=qp.l, u=qp.u, Ax=qp.A.data, Px=qp.P.data)
            else:
                self._solver.update(q=qp.q, l=qp.l, u=qp.u, Ax=qp.A.data)
            self._solver.warm_start(x=warm_x, y=warm_y)
        else:
            # the same calls the public ``update``/``solve`` make, without their copies; the
            # QP's bounds are already within +-OSQP_INFTY (``mpc_qp.INF``)
            ext.update_data_vec(q=qp.q, l=qp.l, u=qp.u)
            ext.update_data_mat(
                P_x=qp.P.data if hessian_changed else None, P_i=None, A_x=qp.A.data, A_i=None
            )
            ext.warm_start(warm_x, warm_y)
        x, y, info = self._run()
        status, iterations, run_time = info.status_val, info.iter, info.run_time
        if self._refine and self._early(info):
            # go on from the last iterate at refine_eps_rel (within what is left of the time
            # limit); keep this solution unless the continuation solves too
            self._send_settings(
                self.settings.refine_eps_rel,
                self.settings.time_limit - run_time,
                self._refine_check,
            )
            try:
                # the same q again: it resets OSQP's status, which a bare second solve keeps
                # at "solved" when it ends at max_iter (osqp 1.1.3)
                if ext is None:
                    self._solver.update(q=qp.q)
                else:
                    ext.update_data_vec(q=qp.q, l=None, u=None)
                x2, y2, more = self._run()  # warm_starting: ADMM resumes from its last iterate
            finally:  # the next QP starts with the configured settings, even after a raise
                self._send_settings(
                    self.settings.eps_rel, self.settings.time_limit, self._first_check
                )
            iterations, run_time = iterations + more.iter, run_time + more.run_time
            if more.status_val == _SOLVED:
                x, y = x2, y2
        wall = time.perf_counter() - t0
        return check_solution(
            qp,
            self.settings,
            x,
            y,
            map_status(status),
            int(iterations),
            wall,
            float(run_time),
        )

    def _refused(self, qp: MPCQuadraticProgram) -> bool:
        """Whether a bound of ``qp`` is one OSQP must not be sent: a row with l > u, which
        its update refuses (printing an error, and then solving the previous QP again), as
        a lower bound past its infinity gives; or a NaN bound, which it would take."""
        ordered = np.less_equal(qp.l, qp.u, out=self._ordered)
        return np.count_nonzero(ordered) != qp.m

    def _run(self):
        """One OSQP solve from its current state: (x, y, info).

        OSQP replaces Python's SIGINT handler with its own while it solves, which stops the
        solve with status "interrupted" (printing a line), and puts Python's back after; a
        Ctrl-C that lands after its last check of the flag is lost. So SIGINT is blocked in
        this thread for the solve (milliseconds): a press waits, and reaches the program's
        own handler (or KeyboardInterrupt) as the block ends. One that OSQP still catches
        (delivered to another thread of the process) is raised again once OSQP has put
        Python's handler back; the solve itself is then a failed one
        (``SolveStatus.INTERRUPTED``).
        """
        with sigint.held():
            if self._ext is None:
                res = self._solver.solve(raise_error=False)
                x, y, info = res.x, res.y, res.info
            else:
                self._ext.solve()
                solution = self._ext.solution
                x, y, info = solution.x, solution.y, self._ext.info
        if info.status_val == _INTERRUPTED:
            signal.raise_signal(signal.SIGINT)
        return x, y, info

    def _early(self, info) -> bool:
        """Solved at the first termination check (and, under a ``time_limit``, with time
        left for a continuation)."""
        if info.iter > self._first_check or info.status_val != _SOLVED:
            return False
        limit = self.settings.time_limit
        return limit <= 0 or info.run_time < limit

    def _send_settings(self, eps_rel: float, time_limit: float, check_termination: int) -> None:
        """Change OSQP's settings for the next solve.

        Parameters
        ----------
        eps_rel : OSQP's relative tolerance
        time_limit : its time limit (s), sent only when ``SolverConfig.time_limit`` is set
        check_termination : its ADMM iterations between termination checks
        """
        s = self._solver.settings
        s.eps_rel = eps_rel
        s.check_termination = check_termination
        if self.settings.time_limit > 0:
            s.time_limit = time_limit
        if self._ext is not None:
            self._ext.update_settings(s)
        else:  # the public call loops over every setting
            self._solver.update_settings(
                eps_rel=s.eps_rel, check_termination=check_termination, time_limit=s.time_limit
            )


def check_solution(qp, settings, x, y, status, iterations, solver_time, solve_time):
    """Apply our own acceptance test to a back-end's answer and build a QPSolution.

    Parameters
    ----------
    qp : the QP that was solved (its bounds and ``matvec``)
    settings : ``residual_tolerance`` and ``max_abs_value`` of the check
    x, y : the back-end's primal (n,) and dual (m,) vectors, or None
    status : the back-end's status, mapped to a ``SolveStatus``
    iterations : the back-end's iterations
    solver_time : wall time inside the back-end's calls (s)
    solve_time : the back-end's self-reported time (s)
    """
    x = np.asarray(x, dtype=float) if x is not None else np.full(qp.n, np.nan)
    y = np.asarray(y, dtype=float) if y is not None else np.zeros(qp.m)
    residual = np.inf
    # NaN propagates through abs and max; the largest magnitude catches finite garbage
    size = float(np.abs(x).max()) if x.shape == (qp.n,) else math.nan
    if math.isfinite(size):
        Az = qp.matvec(x)
        short = qp.l - Az
        np.maximum(short, Az - qp.u, out=short)
        residual = max(0.0, float(short.max()))
        if status.usable:
            if size > settings.max_abs_value or not math.isfinite(float(y.sum())):
                status = SolveStatus.NUMERICAL_ERROR
            elif residual > settings.residual_tolerance:
                status = SolveStatus.RESIDUAL_CHECK_FAILED
    elif status.usable:
        status = SolveStatus.NUMERICAL_ERROR
    return QPSolution(status, x, y, iterations, solver_time, solve_time, residual)

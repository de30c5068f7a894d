"""OSQP (1.x) behind a value-only update interface, with our own acceptance check.

OSQP returns a solution vector whatever its status (finite garbage on an infeasible
problem), so a solution is used only when the status says solved *and* its constraint
residual, recomputed here, is small. Status numbers differ between OSQP releases; they are
compared through the named constants of ``osqp.SolverStatus`` only.
"""

import math
import time
from dataclasses import dataclass

import numpy as np
import osqp

from sqp_formation.config import SolverConfig
from sqp_formation.errors import DimensionError
from sqp_formation.mpc_qp import INF, MPCQuadraticProgram
from sqp_formation.status import SolveStatus

_S = osqp.SolverStatus
_SOLVED = int(_S.OSQP_SOLVED)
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
    """OSQP's integer status -> SolveStatus (unknown values are UNSOLVED)."""
    return _STATUS_BY_VALUE.get(int(status_val), SolveStatus.UNSOLVED)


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
    """Set up once from the QP's fixed structure; each ``solve`` sends values only."""

    name = "osqp"

    def __init__(self, qp: MPCQuadraticProgram, settings: SolverConfig):
        self.qp = qp
        self.settings = settings
        self._nnz_P, self._nnz_A = qp.P.nnz, qp.A.nnz
        self._zeros_m = np.zeros(qp.m)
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
            warm_starting=True,
            **({"time_limit": settings.time_limit} if settings.time_limit > 0 else {}),
        )
        # the compiled solver behind osqp.OSQP (osqp-python 1.x); None -> public API only
        ext = getattr(self._solver, "_solver", None)
        needed = ("update_data_vec", "update_data_mat", "warm_start", "solve", "info")
        self._ext = ext if ext is not None and all(hasattr(ext, a) for a in needed) else None
        self._first_check = int(self._solver.settings.check_termination)
        self._refine = 0 < settings.refine_eps_rel < settings.eps_rel
        if float(self._solver.constant("OSQP_INFTY")) != INF:
            self._ext = None  # bounds would need clipping: use the public interface

    def solve(self, warm_x: np.ndarray, warm_y: np.ndarray | None, hessian_changed: bool):
        """Send the QP's current values, warm-start, solve and check.

        Parameters
        ----------
        warm_x : (n,) primal warm start; warm_y : (m,) dual warm start or None (zeros)
        hessian_changed : also send P's values (formation terms rewrite them)
        """
        qp = self.qp
        if qp.A.data.shape != (self._nnz_A,) or qp.P.data.shape != (self._nnz_P,):
            raise DimensionError("QP value buffers no longer match the pattern given to setup")
        warm_y = self._zeros_m if warm_y is None else warm_y
        ext = self._ext
        if ext is None:  # the public interface (slower: copies and a derivative cache)
            t0 = time.perf_counter()
            if hessian_changed:
                self._solver.update(q=qp.q, l=qp.l, u=qp.u, Ax=qp.A.data, Px=qp.P.data)
            else:
                self._solver.update(q=qp.q, l=qp.l, u=qp.u, Ax=qp.A.data)
            self._solver.warm_start(x=warm_x, y=warm_y)
            res = self._solver.solve(raise_error=False)
            x, y, status = res.x, res.y, res.info.status_val
            iterations, run_time = res.info.iter, res.info.run_time
            if self._early(res.info):
                self._tighten(run_time)
                self._solver.update(q=qp.q)  # resets the status, see the compiled path
                more = self._solver.solve(raise_error=False)
                self._restore()
                iterations, run_time = iterations + more.info.iter, run_time + more.info.run_time
                if more.info.status_val == _SOLVED:  # else keep the solution at eps_rel
                    x, y = more.x, more.y
            wall = time.perf_counter() - t0
        else:
            # the same calls the public ``update``/``solve`` make, without their copies; the
            # QP's bounds are already within +-OSQP_INFTY (``mpc_qp.INF``)
            t0 = time.perf_counter()
            ext.update_data_vec(q=qp.q, l=qp.l, u=qp.u)
            ext.update_data_mat(
                P_x=qp.P.data if hessian_changed else None, P_i=None, A_x=qp.A.data, A_i=None
            )
            ext.warm_start(warm_x, warm_y)
            ext.solve()
            info, solution = ext.info, ext.solution
            x, y, status = solution.x, solution.y, info.status_val
            iterations, run_time = info.iter, info.run_time
            if self._early(info):
                self._tighten(run_time)
                # the same q again: it resets OSQP's status, which a bare second solve keeps
                # at "solved" when it ends at max_iter (osqp 1.1.3)
                ext.update_data_vec(q=qp.q, l=None, u=None)
                ext.solve()  # warm_starting: ADMM resumes from its last iterate
                self._restore()
                iterations, run_time = iterations + ext.info.iter, run_time + ext.info.run_time
                if ext.info.status_val == _SOLVED:  # else keep the solution at eps_rel
                    x, y = ext.solution.x, ext.solution.y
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

    def _early(self, info) -> bool:
        """Solved at the first termination check, with a tighter ``refine_eps_rel`` to go on
        to (and, under a ``time_limit``, time left for it)."""
        if not (self._refine and info.iter <= self._first_check and info.status_val == _SOLVED):
            return False
        limit = self.settings.time_limit
        return limit <= 0 or info.run_time < limit

    def _tighten(self, spent: float) -> None:
        """Settings for the continuation: ``refine_eps_rel``, and what is left of the time
        limit after ``spent`` seconds."""
        s = self._solver.settings
        s.eps_rel = self.settings.refine_eps_rel
        if self.settings.time_limit > 0:
            s.time_limit = self.settings.time_limit - spent
        self._send_settings()

    def _restore(self) -> None:
        s = self._solver.settings
        s.eps_rel = self.settings.eps_rel
        if self.settings.time_limit > 0:
            s.time_limit = self.settings.time_limit
        self._send_settings()

    def _send_settings(self) -> None:
        if self._ext is not None:
            self._ext.update_settings(self._solver.settings)
        else:  # the public call loops over every setting
            s = self._solver.settings
            self._solver.update_settings(eps_rel=s.eps_rel, time_limit=s.time_limit)


def check_solution(qp, settings, x, y, status, iterations, solver_time, solve_time):
    """Apply our own acceptance test to a back-end's answer and build a QPSolution."""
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

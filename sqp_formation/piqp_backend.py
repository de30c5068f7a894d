"""PIQP (0.7) behind the value-only update interface of ``OSQPBackend``.

PIQP solves min 1/2 z'Pz + c'z s.t. A_eq z = b, h_l <= G z <= h_u, x_l <= z <= x_u. Our
rows l <= A z <= u are split once, when the back-end is built, through index maps that
never change:

- equalities: the initial-state and dynamics rows, which are equalities by construction
  (other rows can have l == u at some steps only, e.g. the slack of an unused slot pinned
  to zero, so they stay inequalities with equal bounds);
- variable bounds: every other row with a single entry, of coefficient 1, on a variable no
  other such row bounds (the input bounds and slack >= 0);
- two-sided inequalities: the rest.

PIQP is set up at the first ``solve``, from the first values written; every later ``solve``
copies the current values into those blocks and calls PIQP's ``update`` with the same
sparsity patterns (explicit zeros kept). PIQP 0.7 has no warm start
(an interior-point method starts from its own initial point): ``warm_x`` and ``warm_y``
are accepted and ignored. The duals are returned in our row order with OSQP's signs
(y > 0 on an active upper bound, y < 0 on an active lower one), and the solution goes
through our own acceptance test (``osqp_backend.check_solution``).
"""

import time

import numpy as np
import piqp
import scipy.sparse as sp

from sqp_formation.config import SolverConfig
from sqp_formation.errors import DimensionError
from sqp_formation.mpc_qp import INF, MPCQuadraticProgram
from sqp_formation.osqp_backend import QPSolution, check_solution
from sqp_formation.status import SolveStatus

_STATUS = {
    piqp.PIQP_SOLVED: SolveStatus.SOLVED,
    piqp.PIQP_MAX_ITER_REACHED: SolveStatus.MAX_ITER,
    piqp.PIQP_PRIMAL_INFEASIBLE: SolveStatus.PRIMAL_INFEASIBLE,
    piqp.PIQP_DUAL_INFEASIBLE: SolveStatus.DUAL_INFEASIBLE,
    piqp.PIQP_NUMERICS: SolveStatus.NUMERICAL_ERROR,
    piqp.PIQP_UNSOLVED: SolveStatus.UNSOLVED,
    piqp.PIQP_INVALID_SETTINGS: SolveStatus.SOLVER_ERROR,
}
_STATUS_BY_VALUE = {int(piqp_status.value): ours for piqp_status, ours in _STATUS.items()}

PIQP_MAX_ITER = 250
"""PIQP's own default iteration limit; ``SolverConfig.max_iter`` (sized for ADMM) only
lowers it."""


def map_status(status) -> SolveStatus:
    """PIQP's status -> SolveStatus.

    Parameters
    ----------
    status : ``piqp.Status`` or its integer value; unknown values are ``UNSOLVED``

    Returns
    -------
    SolveStatus
    """
    value = int(getattr(status, "value", status))
    return _STATUS_BY_VALUE.get(value, SolveStatus.UNSOLVED)


def _row_block(A: sp.csc_matrix, rows: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray]:
    """The rows ``rows`` of ``A`` (in that order) as a CSC matrix with sorted indices, and
    the position in ``A.data`` of each of its entries (explicit zeros kept)."""
    marker = sp.csc_matrix((np.arange(1.0, A.nnz + 1.0), A.indices, A.indptr), shape=A.shape)
    block = sp.csc_matrix(marker[rows])
    block.sort_indices()
    source = block.data.astype(np.intp) - 1
    return sp.csc_matrix((A.data[source], block.indices, block.indptr), shape=block.shape), source


def _selector(indices: np.ndarray) -> slice | np.ndarray:
    """A slice when ``indices`` are consecutive (a view, no gather), else the indices."""
    if indices.size and np.array_equal(indices, np.arange(indices[0], indices[0] + indices.size)):
        return slice(int(indices[0]), int(indices[0]) + indices.size)
    return indices


class PIQPBackend:
    """PIQP's sparse solver, split into PIQP's blocks once from the QP's fixed structure,
    set up at the first ``solve``, then sent values only.

    Parameters
    ----------
    qp : MPCQuadraticProgram
        The fixed-pattern QP whose value buffers (``P.data``, ``q``, ``A.data``, ``l``,
        ``u``) are read at every solve.
    settings : SolverConfig
        ``piqp_eps`` is PIQP's residual and duality-gap tolerance (absolute and relative);
        ``max_iter`` lowers PIQP's own limit (250 interior-point iterations);
        ``residual_tolerance`` and ``max_abs_value`` drive our acceptance test. The
        OSQP-only settings (``polish``, ``adaptive_rho``, ``refine_eps_rel`` and
        ``refine_check_termination``) do not apply, and ``time_limit`` is not enforced:
        PIQP 0.7 has no time limit.

    Attributes
    ----------
    equality_rows, inequality_rows, bound_rows : our rows sent to PIQP as A_eq z = b, as
        h_l <= G z <= h_u and as x_l <= z <= x_u, each in PIQP's order
    bound_variables : the variable each of ``bound_rows`` bounds
    """

    name = "piqp"

    def __init__(self, qp: MPCQuadraticProgram, settings: SolverConfig):
        self.qp = qp
        self.settings = settings
        A = qp.A
        if A.format != "csc" or not A.has_sorted_indices:
            raise DimensionError("MPCQuadraticProgram.A must be a CSC matrix with sorted indices")
        self._nnz_P, self._nnz_A = qp.P.nnz, qp.A.nnz
        m, n = qp.m, qp.n
        equality = np.zeros(m, dtype=bool)
        equality[qp.init_rows] = True
        equality[qp.dyn_rows.ravel()] = True
        entry_row = A.indices  # the row of each entry of A.data
        entries_per_row = np.bincount(entry_row, minlength=m)
        single = ~equality[entry_row] & (entries_per_row[entry_row] == 1)
        single &= A.data == 1.0  # constant coefficients written when the QP is built
        entry_col = np.repeat(np.arange(n), np.diff(A.indptr))
        position = np.flatnonzero(single)
        # a variable bounded by several rows keeps them all as inequalities
        once = np.bincount(entry_col[position], minlength=n)[entry_col[position]] == 1
        position = position[once]
        order = np.argsort(entry_row[position], kind="stable")
        self._bound_position = position[order]
        self.bound_rows = entry_row[self._bound_position]
        self.bound_variables = entry_col[self._bound_position]
        is_bound = np.zeros(m, dtype=bool)
        is_bound[self.bound_rows] = True
        self.equality_rows = np.flatnonzero(equality)
        self.inequality_rows = np.flatnonzero(~equality & ~is_bound)

        self._A_eq, self._eq_source = _row_block(A, self.equality_rows)
        self._G, self._g_source = _row_block(A, self.inequality_rows)
        self._b = np.zeros(self.equality_rows.size)
        self._h_l = np.empty(self.inequality_rows.size)
        self._h_u = np.empty(self.inequality_rows.size)
        self._x_l = np.full(n, -INF)  # PIQP reads +-1e30 as infinite, as OSQP does
        self._x_u = np.full(n, INF)
        self._eq_select = _selector(self.equality_rows)
        self._free = np.zeros(self.inequality_rows.size, dtype=bool)
        self._upper_free = np.zeros(self.inequality_rows.size, dtype=bool)

        self._solver = piqp.SparseSolver()
        piqp_settings = self._solver.settings
        piqp_settings.verbose = False
        piqp_settings.compute_timings = True
        eps = settings.piqp_eps
        piqp_settings.eps_abs = piqp_settings.eps_rel = eps
        piqp_settings.eps_duality_gap_abs = piqp_settings.eps_duality_gap_rel = eps
        piqp_settings.max_iter = min(int(settings.max_iter), PIQP_MAX_ITER)
        # PIQP re-runs its Ruiz scaling at every update (``preconditioner_reuse_on_update``
        # off): keeping the first QP's scaling saved no time per solve on captured swap4
        # and obstacle QPs, and lost accuracy
        self._set_up = False

    def _write_values(self) -> None:
        """Copy the QP's current A, l and u into PIQP's blocks (through the setup maps)."""
        qp = self.qp
        data = qp.A.data
        data.take(self._eq_source, out=self._A_eq.data)
        data.take(self._g_source, out=self._G.data)
        self._b[:] = qp.l[self._eq_select]
        h_l, h_u = self._h_l, self._h_u
        qp.l.take(self.inequality_rows, out=h_l)
        qp.u.take(self.inequality_rows, out=h_u)
        free, upper_free = self._free, self._upper_free
        np.less_equal(h_l, -INF, out=free)
        np.greater_equal(h_u, INF, out=upper_free)
        free &= upper_free
        if free.any():
            # what PIQP itself does with such a row (0 in [-1, 1]), without its warning on
            # stderr at every update: the row's values zero, bounds -1 and 1
            h_l[free] = -1.0
            h_u[free] = 1.0
            np.putmask(self._G.data, free.take(self._G.indices), 0.0)
        self._x_l[self.bound_variables] = qp.l.take(self.bound_rows)
        self._x_u[self.bound_variables] = qp.u.take(self.bound_rows)

    def solve(self, warm_x, warm_y, hessian_changed: bool) -> QPSolution:
        """Send the QP's current values, solve and check.

        Parameters
        ----------
        warm_x : (n,) primal warm start; ignored (PIQP 0.7 has no warm start)
        warm_y : (m,) dual warm start or None; ignored
        hessian_changed : also send P's values (formation terms rewrite them)

        Returns
        -------
        QPSolution
            The ``check_solution`` result: x (n,), y (m,) in our row order with OSQP's
            signs, PIQP's iterations, the wall time of the update and solve calls
            (``solver_time``) and PIQP's own update + solve time (``solve_time``). The
            first solve sets PIQP up (symbolic and numeric factorisation, scaling) instead
            of updating it, and its times include that.
        """
        qp = self.qp
        if qp.A.data.shape != (self._nnz_A,) or qp.P.data.shape != (self._nnz_P,):
            raise DimensionError("QP value buffers no longer match the pattern given to setup")
        if not (qp.A.data.take(self._bound_position) == 1.0).all():
            raise DimensionError("a variable-bound row of A no longer has coefficient 1")
        if not (qp.l[self._eq_select] == qp.u[self._eq_select]).all():
            raise DimensionError("an initial-state or dynamics row is not an equality (l != u)")
        self._write_values()
        solver = self._solver
        t0 = time.perf_counter()
        updated = self._set_up
        if updated:
            solver.update(
                P=qp.P if hessian_changed else None,
                c=qp.q,
                A=self._A_eq,
                b=self._b,
                G=self._G,
                h_l=self._h_l,
                h_u=self._h_u,
                x_l=self._x_l,
                x_u=self._x_u,
            )
        else:  # once, from the first values written (the structure is fixed already)
            solver.setup(
                qp.P, qp.q, self._A_eq, self._b, self._G, self._h_l, self._h_u, self._x_l, self._x_u
            )
            self._set_up = True
        status = solver.solve()
        wall = time.perf_counter() - t0
        result = solver.result
        info = result.info
        y = np.empty(qp.m)  # returned: a new array at every solve
        y[self._eq_select] = result.y
        y[self.inequality_rows] = result.z_u - result.z_l
        variables = self.bound_variables
        y[self.bound_rows] = result.z_bu[variables] - result.z_bl[variables]
        return check_solution(
            qp,
            self.settings,
            result.x.copy(),
            y,
            map_status(status),
            int(info.iter),
            wall,
            float((info.update_time if updated else info.setup_time) + info.solve_time),
        )


__all__ = ["PIQPBackend", "map_status"]

"""The convexified MPC as a sparse QP whose structure is fixed at setup.

Decision vector z = [q_0 .. q_N, u_0 .. u_{N-1}, slacks]. OSQP's form is

    minimise 1/2 z' P z + q' z   subject to   l <= A z <= u.

Row blocks of A, in order: initial state (eq. 4.8a), affine dynamics (4.8b), input bounds
(4.8d, intersected with the SQP trust region), the speed polygon (polar robot), map bounds
(4.8c), one block of position half-planes per constraint class (obstacles, eq. 4.11a;
robots, 4.12/4.13), and slack >= 0. The cost has a constant part (eqs. 4.6, 4.9 where they
are quadratic in the variables) plus Gauss–Newton groups rewritten each step (the polar
robot's phi, Delta v and Delta phi costs). Every block's entries are registered once; each
step writes values only.
"""

from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from linearize.gauss_newton import POLAR_GROUPS
from sqp_formation._compiled import csc_matvec, csr_matvec
from sqp_formation.config import OSQP_INFINITY, ControllerConfig, Relaxation
from sqp_formation.errors import DimensionError
from sqp_formation.sparse_pattern import PatternBuilder

INF = OSQP_INFINITY
"""Infinite bound, OSQP's own (OSQP_INFTY): every bound is written already within +-INF,
so the values go to the solver as they are."""


@dataclass(frozen=True)
class GaussNewtonBlock:
    """A group of Gauss–Newton residuals w_r (J_r . z[variables_r] + d_r)^2 declared by a term.

    Attributes
    ----------
    name : the group's key in ``ConvexSubproblem.gauss_newton``
    variables : ``f(states (N+1, nx), inputs (N, nu)) -> (R, k)`` indices into z of each
        residual's k variables, from the QP's index arrays
    """

    name: str
    variables: Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class QPStructure:
    """The QP's blocks, as the terms of the convexified problem declare them at setup.

    Attributes
    ----------
    halfplanes : constraint class -> slots (rows n . p_k >= b at every step k = 1..N)
    polar : inputs are the polar robot's world velocity [a, b, omega]: the speed polygon
        rows (4 per stage) and v^2 = a^2 + b^2 in the cost
    gauss_newton : the Gauss–Newton groups, in the order their blocks are summed into P
    formation_slots : formation neighbours F (the band rows are (2, F, N))
    formation_band : add the band rows |d_ij - d_bar_ij| <= epsilon
    """

    halfplanes: dict[str, int]
    polar: bool = False
    gauss_newton: tuple[GaussNewtonBlock, ...] = ()
    formation_slots: int = 0
    formation_band: bool = False


@dataclass(frozen=True)
class HalfPlaneBlock:
    """Index maps of one class of half-plane constraints n . p_k >= b, k = 1..N.

    Attributes
    ----------
    name : the constraint class ("obstacle", "robot")
    slots : rows per predicted step
    relaxation : the class's hard/soft setting and slack prices
    rows : (slots, N) constraint rows
    normal_index : (slots, N, 2) positions in A.data of the normal's x and y entries
    slack : (slots, N) slack variable indices, or None when hard
    """

    name: str
    slots: int
    relaxation: Relaxation
    rows: np.ndarray
    normal_index: np.ndarray
    slack: np.ndarray | None


class MPCQuadraticProgram:
    """Structure (fixed) and value buffers (rewritten each step) of one robot's QP.

    Parameters
    ----------
    config : ControllerConfig (horizon, weights, map bounds, relaxation of each class)
    nx, nu : state and input dimensions of the model
    structure : the blocks the terms declared (``QPStructure``); the QP knows nothing of
        SQP modes, only of the blocks it is given

    Attributes
    ----------
    P, A : scipy CSC matrices; ``P.data`` and ``A.data`` are the value buffers
    q, l, u : (n,), (m,), (m,) value buffers
    states : (N+1, nx) indices of the states in z; inputs : (N, nu)
    """

    def __init__(self, config: ControllerConfig, nx: int, nu: int, structure: QPStructure):
        mpc = config.mpc
        N = mpc.horizon
        self.config = config
        self.structure = structure
        self.horizon, self.nx, self.nu = N, nx, nu
        self.polar = polar = structure.polar
        self.halfplane_slots = halfplane_slots = dict(structure.halfplanes)
        formation_slots, formation_band = structure.formation_slots, structure.formation_band

        # -- variables ---------------------------------------------------------------
        n = 0

        def take(shape) -> np.ndarray:
            nonlocal n
            size = int(np.prod(shape))
            out = np.arange(n, n + size).reshape(shape)
            n += size
            return out

        self.states = take((N + 1, nx))
        self.inputs = take((N, nu))
        # both blocks are contiguous: slices view them without fancy indexing
        self.state_slice = slice(0, (N + 1) * nx)
        self.input_slice = slice((N + 1) * nx, (N + 1) * nx + N * nu)
        map_rel = config.relaxation.map
        self.has_map = mpc.map_bounds is not None
        self.map_slack = take((N, 2)) if self.has_map and map_rel.soft else None
        block_vars = {}
        for name, slots in halfplane_slots.items():
            rel = getattr(config.relaxation, name)
            block_vars[name] = take((slots, N)) if rel.soft and slots > 0 else None
        F = int(formation_slots)
        self.formation_slots = F
        rel_form = config.relaxation.formation
        self.band_slack = take((F, N)) if formation_band and F and rel_form.soft else None
        self.n = n

        # -- rows ----------------------------------------------------------------------
        m = 0

        def rows(shape) -> np.ndarray:
            nonlocal m
            size = int(np.prod(shape))
            out = np.arange(m, m + size).reshape(shape)
            m += size
            return out

        entries: list[tuple] = []
        self.init_rows = rows((nx,))
        entries.append(("init", self.init_rows, self.states[0]))
        self.dyn_rows = rows((N, nx))
        entries.append(("dyn_next", self.dyn_rows, self.states[1:]))
        entries.append(
            ("dyn_A", self.dyn_rows[:, :, None], self.states[:-1][:, None, :])
        )  # (N, nx, nx)
        entries.append(("dyn_B", self.dyn_rows[:, :, None], self.inputs[:, None, :]))
        self.input_rows = rows((N, nu))
        entries.append(("input", self.input_rows, self.inputs))
        self.speed_rows = None
        if polar:
            self.speed_rows = rows((N, 4))
            cols = np.broadcast_to(self.inputs[:, None, :2], (N, 4, 2))
            entries.append(("speed", self.speed_rows[:, :, None], cols))
        pos = self.states[1:, :2]  # (N, 2) positions of q_1..q_N
        if self.has_map:
            if self.map_slack is None:
                self.map_rows = rows((N, 2))
                entries.append(("map", self.map_rows, pos))
            else:
                self.map_rows = rows((2, N, 2))  # [lower, upper]
                entries.append(("map", self.map_rows, np.broadcast_to(pos, (2, N, 2))))
                sign = np.array([1.0, -1.0])[:, None, None]
                entries.append(
                    ("map_slack", self.map_rows, np.broadcast_to(self.map_slack, (2, N, 2)))
                )
                self._map_slack_sign = np.broadcast_to(sign, (2, N, 2)).ravel()
        self.blocks: dict[str, HalfPlaneBlock] = {}
        block_rows = {}
        for name, slots in halfplane_slots.items():
            r = rows((slots, N))
            block_rows[name] = r
            entries.append((f"hp_{name}", r[:, :, None], np.broadcast_to(pos, (slots, N, 2))))
            if block_vars[name] is not None:
                entries.append((f"hp_slack_{name}", r, block_vars[name]))
        self.band_rows = None
        if formation_band and F:
            self.band_rows = rows((2, F, N))  # [lower, upper]
            cols = np.broadcast_to(pos[None, None], (2, F, N, 2))
            entries.append(("band", self.band_rows[..., None], cols))
            if self.band_slack is not None:
                entries.append(
                    ("band_slack", self.band_rows, np.broadcast_to(self.band_slack, (2, F, N)))
                )
        slack_vars = [
            s for s in [self.map_slack, *block_vars.values(), self.band_slack] if s is not None
        ]
        all_slack = (
            np.concatenate([s.ravel() for s in slack_vars]) if slack_vars else np.zeros(0, int)
        )
        self.slack_rows = rows((all_slack.size,))
        entries.append(("slack_nonneg", self.slack_rows, all_slack))
        self.all_slack = all_slack
        self.m = m

        pattern = PatternBuilder(m, n)
        tokens = {key: pattern.add(r, c) for key, r, c in entries}
        self.A, index = pattern.build()
        self._a_index = {key: index[tok] for key, tok in tokens.items()}
        for name, slots in halfplane_slots.items():
            self.blocks[name] = HalfPlaneBlock(
                name=name,
                slots=slots,
                relaxation=getattr(config.relaxation, name),
                rows=block_rows[name],
                normal_index=self._a_index[f"hp_{name}"],
                slack=block_vars[name],
            )
        # constraint class -> (its rows, its slack variables or None when hard)
        self.class_rows: dict[str, tuple[np.ndarray, np.ndarray | None]] = {
            name: (block.rows.ravel(), None if block.slack is None else block.slack.ravel())
            for name, block in self.blocks.items()
        }
        if self.has_map:
            slack = None if self.map_slack is None else self.map_slack.ravel()
            self.class_rows["map"] = (self.map_rows.ravel(), slack)
        if self.band_rows is not None:
            slack = None if self.band_slack is None else self.band_slack.ravel()
            self.class_rows["formation"] = (self.band_rows.ravel(), slack)

        # -- constant entries of A -------------------------------------------------------
        data = self.A.data
        data[self._a_index["init"]] = 1.0
        data[self._a_index["dyn_next"]] = 1.0
        data[self._a_index["input"]] = 1.0
        if self.has_map:
            data[self._a_index["map"]] = 1.0
            if self.map_slack is not None:
                data[self._a_index["map_slack"].ravel()] = self._map_slack_sign
        for block in self.blocks.values():
            if block.slack is not None:
                data[self._a_index[f"hp_slack_{block.name}"]] = 1.0
        data[self._a_index["slack_nonneg"]] = 1.0
        if self.band_slack is not None:
            sign = np.array([1.0, -1.0])[:, None, None]
            data[self._a_index["band_slack"]] = np.broadcast_to(sign, self.band_rows.shape)

        # -- cost (eqs. 4.6, 4.9; OSQP minimises 1/2 z'Pz + q'z, so weights double) ------
        self._build_cost(config, block_vars)

        # -- bounds ------------------------------------------------------------------------
        self.l = np.full(m, -INF)
        self.u = np.full(m, INF)
        self.l[self.slack_rows] = 0.0
        for block in self.blocks.values():
            self.l[block.rows] = -INF
        if self.has_map:
            (xmin, xmax), (ymin, ymax) = mpc.map_bounds
            lo, hi = np.array([xmin, ymin]), np.array([xmax, ymax])
            if self.map_slack is None:
                self.l[self.map_rows] = lo
                self.u[self.map_rows] = hi
            else:
                self.l[self.map_rows[0]] = lo
                self.u[self.map_rows[1]] = hi
        self._build_shift_maps(block_vars, block_rows)
        self._written_dynamics = None
        self._written_bounds = None
        self._written_speed_bound = None
        self._written_halfplanes: dict = {}
        self._written_active: dict = {}
        self._target = np.zeros((N + 1, nx))
        self._build_views()

    # ------------------------------------------------------------------------------------
    def _build_cost(self, config: ControllerConfig, block_vars: dict) -> None:
        mpc, N, nx = config.mpc, self.horizon, self.nx
        pattern = PatternBuilder(self.n, self.n, upper_triangular=True)
        X, U = self.states, self.inputs
        t_state = pattern.add(
            np.stack([X[:, 0], X[:, 0], X[:, 1]] + ([X[:, 2]] if nx == 3 else []), axis=1),
            np.stack([X[:, 0], X[:, 1], X[:, 1]] + ([X[:, 2]] if nx == 3 else []), axis=1),
        )
        t_udiag = pattern.add(U, U)
        t_uoff = pattern.add(U[:-1], U[1:]) if N > 1 else None
        slack_weights = []
        if self.map_slack is not None:
            slack_weights.append((self.map_slack.ravel(), config.relaxation.map))
        if self.band_slack is not None:
            slack_weights.append((self.band_slack.ravel(), config.relaxation.formation))
        for name, var in block_vars.items():
            if var is not None:
                slack_weights.append((var.ravel(), getattr(config.relaxation, name)))
        quad = [(v, rel) for v, rel in slack_weights if rel.l2_weight > 0]
        t_slack = [pattern.add(v, v) for v, _ in quad]
        self.gauss_newton_vars = {
            block.name: block.variables(X, U) for block in self.structure.gauss_newton
        }
        t_gn = {
            name: (pattern.add(var[:, :, None], var[:, None, :]), var)
            for name, var in self.gauss_newton_vars.items()
        }
        self.P, index = pattern.build()
        # one bincount per step adds every Gauss–Newton block into P and q
        self._gn_names = list(t_gn)
        self._gn_P_index = (
            np.concatenate([index[tok].ravel() for tok, _ in t_gn.values()])
            if t_gn
            else np.zeros(0, int)
        )
        # a k x k block lands on the upper triangle: (i, j) and (j, i) meet in one entry
        self._gn_P_scale = (
            np.concatenate(
                [
                    np.broadcast_to(
                        np.where(np.eye(v.shape[1], dtype=bool), 1.0, 0.5),
                        (v.shape[0], v.shape[1], v.shape[1]),
                    ).ravel()
                    for _, v in t_gn.values()
                ]
            )
            if t_gn
            else np.zeros(0)
        )
        self._gn_slices, h0, g0 = {}, 0, 0
        for name, (_, var) in t_gn.items():
            r, k = var.shape
            self._gn_slices[name] = (slice(h0, h0 + r * k * k), slice(g0, g0 + r * k))
            h0, g0 = h0 + r * k * k, g0 + r * k
        self._gn_q_index = (
            np.concatenate([var.ravel() for _, var in t_gn.values()]) if t_gn else np.zeros(0, int)
        )
        nnz = self.P.nnz
        P_scatter = sp.csr_matrix(
            (self._gn_P_scale, (self._gn_P_index, np.arange(h0))), shape=(nnz, h0)
        )
        q_scatter = sp.csr_matrix(
            (np.ones(g0), (self._gn_q_index, np.arange(g0))), shape=(self.n, g0)
        )
        self._build_group_writer(P_scatter, q_scatter, h0, g0)
        self._build_polar_writer()
        self.state_cost_index = index[t_state]  # (N+1, 4 or 3): xx, xy, yy[, tt]

        if nx == 3:
            w_stage, w_final = np.array(mpc.state_weight), np.array(mpc.terminal_weight)
            r, e = np.array(mpc.input_weight), np.array(mpc.effort_weight)
            if self.polar:
                # inputs [a, b, omega]: v^2 = a^2 + b^2 is exact; the phi, Delta v and
                # Delta phi costs are Gauss–Newton groups; Delta omega stays exact
                r = np.array([mpc.input_weight[0], mpc.input_weight[0], mpc.input_weight[2]])
                e = np.array([0.0, 0.0, mpc.effort_weight[2]])
        else:  # single integrator: position weights, speed weights on both components
            w_stage = np.array(mpc.state_weight[:2])
            w_final = np.array(mpc.terminal_weight[:2])
            r = np.full(2, mpc.input_weight[0])
            e = np.full(2, mpc.effort_weight[0])
        self.state_weights = np.vstack([np.tile(w_stage, (N, 1)), w_final])  # (N+1, nx)
        self._minus_2w = -2.0 * self.state_weights
        self.effort_weight = e
        self._minus_2e = -2.0 * e
        W = self.state_weights
        state_vals = [2 * W[:, 0], np.zeros(N + 1), 2 * W[:, 1]]
        if nx == 3:
            state_vals.append(2 * W[:, 2])
        self.P.data[self.state_cost_index] = np.stack(state_vals, axis=1)
        n_effort = np.ones(N)
        n_effort[:-1] += 1.0  # u_n appears in du_n and du_{n+1}
        self.P.data[index[t_udiag]] = 2 * r + 2 * e * n_effort[:, None]
        if t_uoff is not None:
            self.P.data[index[t_uoff]] = -2 * e
        for tok, (_, rel) in zip(t_slack, quad, strict=True):
            self.P.data[index[tok]] = 2 * rel.l2_weight
        self.P_base = self.P.data.copy()
        # where P's diagonal sits in P.data (the pattern is fixed), for ``_hessian_matvec``
        cols = np.repeat(np.arange(self.n), np.diff(self.P.indptr))
        self._diagonal_index = np.flatnonzero(self.P.indices == cols)
        self._diagonal_column = cols[self._diagonal_index]

        self.q = np.zeros(self.n)
        for var, rel in slack_weights:
            self.q[var] = rel.l1_weight
        self.q_base = self.q.copy()

    def _build_group_writer(self, P_scatter, q_scatter, h0: int, g0: int) -> None:
        """Buffers and scatters of the Gauss–Newton groups.

        Each group's blocks 2 w J J' (R, k, k) and gradients 2 w d J (R, k) are written
        into views of one buffer each (the polar groups first), then one sparse mat-vec adds
        them all into P's values and one into q.
        """
        self._gn_hess, self._gn_grad = np.zeros(h0), np.zeros(g0)
        self._gn_views = {}
        for name, (h, g) in self._gn_slices.items():
            r, k = self.gauss_newton_vars[name].shape
            self._gn_views[name] = (
                self._gn_hess[h].reshape(r, k, k),
                self._gn_grad[g].reshape(r, k),
            )
        self._gn_P_scatter = (P_scatter.shape[0], h0, *_csr_arrays(P_scatter))
        self._gn_q_scatter = (q_scatter.shape[0], g0, *_csr_arrays(q_scatter))
        polar = [name for name in POLAR_GROUPS if name in self._gn_slices]
        self._gn_rest = [name for name in self._gn_slices if name not in polar]

    def _build_polar_writer(self) -> None:
        """Index maps that write the polar groups' blocks from their factors.

        ``PolarInputTerms`` holds, per stage n, g = d phi / d(a, b) and e = d v / d(a, b);
        every Jacobian entry of the three groups is, up to its sign, one of them at stage n
        or n-1, or 1, or 0:
            "phi"  (g_n, -1),   "dv"  (e_n, -e_n-1),   "dphi"  (g_n, -1, -g_n-1, 1),
        with zeros for the "previous" variables of row 0. So each block entry
        (2 w J_i) J_j is (s 2 w F_l) F_r, s = +-1, with F_l, F_r gathered from a factor
        buffer [g_x, g_y, e_x, e_y, 1, 0] x N (index maps ``left``, ``right``), and each
        gradient entry d (2 w J_i) likewise: the same products, bit for bit, as from the
        expanded ``GaussNewtonTerms``. The signed 2 w of every entry is a linear function
        (``coef``) of (w_phi, w_dv, w_dphi, w_dphi,0), recomputed only when they change.
        """
        self._polar_writer = False
        fused = [name for name in POLAR_GROUPS if name in self._gn_slices]
        if fused != list(POLAR_GROUPS):
            return
        N = self.horizon
        G_X, G_Y, E_X, E_Y, ONE, ZERO = range(6)  # rows of the (6, N) factor buffer
        columns = {  # per group: (factor row, stage offset, sign) of each Jacobian column
            "phi": [(G_X, 0, 1.0), (G_Y, 0, 1.0), (ONE, 0, -1.0)],
            "dv": [(E_X, 0, 1.0), (E_Y, 0, 1.0), (E_X, 1, -1.0), (E_Y, 1, -1.0)],
            "dphi": [
                (G_X, 0, 1.0),
                (G_Y, 0, 1.0),
                (ONE, 0, -1.0),
                (G_X, 1, -1.0),
                (G_Y, 1, -1.0),
                (ONE, 1, 1.0),
            ],
        }
        weight_of = {"phi": 0, "dv": 1, "dphi": 2}  # in (w_phi, w_dv, w_dphi, w_dphi,0)
        h_left, h_right, h_coef, g_const, g_factor, g_coef = [], [], [], [], [], []
        for row, name in enumerate(POLAR_GROUPS):  # the buffers' order: group, n, i (, j)
            cols = columns[name]
            for n in range(N):
                weight = np.eye(4)[3 if name == "dphi" and n == 0 else weight_of[name]]
                # flat index of each column's factor: row r at stage n - back (0 before 0)
                at = [ZERO * N if n < back else r * N + n - back for r, back, _ in cols]
                for fi, (*_, si) in zip(at, cols, strict=True):
                    for fj, (*_, sj) in zip(at, cols, strict=True):
                        h_left.append(fi)
                        h_right.append(fj)
                        h_coef.append(2.0 * si * sj * weight)
                    g_const.append(row * N + n)
                    g_factor.append(fi)
                    g_coef.append(2.0 * si * weight)
        h_end = self._gn_slices[fused[-1]][0].stop
        g_end = self._gn_slices[fused[-1]][1].stop
        assert len(h_left) == h_end and len(g_const) == g_end
        self._polar_factors = np.zeros((6, N))
        self._polar_factors[ONE] = 1.0
        self._polar_hess = (np.asarray(h_left), np.asarray(h_right), np.asarray(h_coef))
        self._polar_grad = (np.asarray(g_const), np.asarray(g_factor), np.asarray(g_coef))
        self._polar_out = (self._gn_hess[:h_end], self._gn_grad[:g_end])
        self._polar_weights = (None, None, None)  # (key, hess's, grad's) of the last weights
        self._polar_writer = True

    def _build_shift_maps(self, block_vars: dict, block_rows: dict) -> None:
        """Index maps that shift a solution one stage forward (warm start)."""

        def shift(perm: np.ndarray, idx: np.ndarray | None, axis: int) -> None:
            if idx is None or idx.shape[axis] < 2:
                return
            head = np.take(idx, np.arange(idx.shape[axis] - 1), axis=axis)
            tail = np.take(idx, np.arange(1, idx.shape[axis]), axis=axis)
            perm[head.ravel()] = tail.ravel()

        primal = np.arange(self.n)
        shift(primal, self.states, 0)
        shift(primal, self.inputs, 0)
        shift(primal, self.map_slack, 0)
        shift(primal, self.band_slack, 1)
        for var in block_vars.values():
            shift(primal, var, 1)
        dual = np.arange(self.m)
        shift(dual, self.dyn_rows, 0)
        shift(dual, self.input_rows, 0)
        shift(dual, self.speed_rows, 0)
        shift(dual, self.band_rows, 2)
        if self.has_map:
            shift(dual, self.map_rows, self.map_rows.ndim - 2)
        for r in block_rows.values():
            shift(dual, r, 1)
        # slack >= 0 rows follow the order of the slack variables
        slack_row_of_var = np.full(self.n, -1)
        slack_row_of_var[self.all_slack] = self.slack_rows
        if self.all_slack.size:
            dual[self.slack_rows] = slack_row_of_var[primal[self.all_slack]]
        self._slack_row_of_var = slack_row_of_var
        self.primal_shift = primal
        self.dual_shift = dual

    def _build_views(self) -> None:
        """Views of the value buffers that the per-step writers fill (no fancy indexing).

        Row blocks are contiguous, so each is a reshaped slice of ``l`` or ``u``; the
        Gauss–Newton buffers are viewed per group as (R, k, k) and (R, k) blocks.
        """

        def view(buffer: np.ndarray, index: np.ndarray) -> np.ndarray:
            start = int(index.flat[0]) if index.size else 0
            assert np.array_equal(index.ravel(), np.arange(start, start + index.size))
            return buffer[start : start + index.size].reshape(index.shape)

        self._init_l, self._init_u = view(self.l, self.init_rows), view(self.u, self.init_rows)
        self._hp_l = {name: view(self.l, b.rows) for name, b in self.blocks.items()}
        self._hp_slack_u = {
            name: view(self.u, self._slack_row_of_var[b.slack])
            for name, b in self.blocks.items()
            if b.slack is not None
        }
        if self.speed_rows is not None:
            self._speed_l, self._speed_u = (
                view(self.l, self.speed_rows),
                view(self.u, self.speed_rows),
            )

    # -- value writers: each control step ------------------------------------------------
    def write(self, sub) -> None:
        """Copy the ``ConvexSubproblem`` ``sub`` into the value buffers (no allocation of
        structure)."""
        self.write_initial_state(sub.state0)
        if sub.dynamics is not self._written_dynamics:  # a linear model is written once
            d = sub.dynamics
            self.write_dynamics(d.A, d.B, d.c)
            self._written_dynamics = sub.dynamics
        if sub.input_lower is not self._written_bounds:  # RTI: the same arrays every step
            self.write_input_bounds(sub.input_lower, sub.input_upper)
            self._written_bounds = sub.input_lower
        self.write_cost(sub.goal, sub.heading_targets, sub.effort_reference)
        if self.polar:
            self.write_speed_polygon(
                sub.speed_normals, sub.speed_bound, sub.speed_forward, sub.speed_cone
            )
        if self.has_gauss_newton:
            self.write_gauss_newton(sub.gauss_newton)
        if self.band_rows is not None:
            self.write_band(sub.formation_band)
        for name, hp in sub.halfplanes.items():
            if hp is self._written_halfplanes.get(name) and _read_only(hp):
                continue  # the same constant terms as last step (e.g. no neighbours)
            self.write_halfplanes(name, hp.normal, hp.offset, hp.active, hp.price)
            self._written_halfplanes[name] = hp

    @property
    def has_gauss_newton(self) -> bool:
        """Whether P changes every step (Gauss–Newton groups present)."""
        return bool(self._gn_names)

    def write_band(self, band) -> None:
        """Rows -eps <= J . p_k + d <= eps of the formation band; ``band`` is
        (J (F, N, 2), d (F, N), eps (F, N) with inf for unused rows) or None (all unused)."""
        F, N = self.formation_slots, self.horizon
        if band is None:
            J, d, eps = np.zeros((F, N, 2)), np.zeros((F, N)), np.full((F, N), INF)
        else:
            J, d, eps = band
            eps = np.minimum(eps, INF)
        self.A.data[self._a_index["band"]] = np.broadcast_to(J[None], (2, F, N, 2))
        self.l[self.band_rows[0]] = np.maximum(-eps - d, -INF)
        self.u[self.band_rows[1]] = np.minimum(eps - d, INF)
        if self.band_slack is not None:
            self.u[self._slack_row_of_var[self.band_slack]] = np.where(eps < INF, INF, 0.0)

    def write_speed_polygon(
        self,
        normals: np.ndarray,
        bound: float,
        forward: np.ndarray | None = None,
        cone: np.ndarray | None = None,
    ):
        """Rows -``bound`` <= normal . (a_n, b_n) <= ``bound`` (m/s); ``normals`` (N, 4, 2).
        Tighter rows at
        some stages (see ``ConvexSubproblem``): ``forward`` (N,) the first pair's lower
        bounds (normal_0 . w >= forward); ``cone`` (N,) bool, normal_0 . w >= 0 and
        normal_3 . w <= 0 (the inscribed polygon's facets at +-22.5 degrees from e,
        -normal_3 being the second)."""
        self.A.data[self._a_index["speed"]] = normals
        if forward is None and cone is None:
            if bound != self._written_speed_bound:  # a constant of the configuration
                self._speed_l[...] = -bound
                self._speed_u[...] = bound
                self._written_speed_bound = bound
            return
        self._speed_l[...] = -bound
        self._speed_u[...] = bound
        if forward is not None:
            self._speed_l[:, 0] = forward
        if cone is not None:
            self._speed_l[cone, 0] = 0.0
            self._speed_u[cone, 3] = 0.0
        self._written_speed_bound = None

    def write_gauss_newton(self, terms) -> None:
        """P = constant part + every group's 2 w J J'; q += 2 w d J (after write_cost).

        ``terms`` maps group names to ``GaussNewtonTerms`` (a missing group contributes
        nothing); a ``GaussNewtonGroups`` with the polar groups in factored form has those
        blocks computed from their factors (``_build_polar_writer``), the same values.
        """
        polar = getattr(terms, "polar", None)
        names = self._gn_views
        if polar is not None and self._polar_writer:
            self._write_polar(polar)
            terms, names = terms.others, self._gn_rest
        for name in names:
            hess, grad = self._gn_views[name]
            t = terms.get(name)
            if t is None:  # no such terms this step (e.g. no formation neighbour)
                hess[...] = 0.0
                grad[...] = 0.0
                continue
            J = t.jacobian
            wJ = (2.0 * t.weight)[:, None] * J
            np.multiply(wJ[:, :, None], J[:, None, :], out=hess)
            np.multiply(t.constant[:, None], wJ, out=grad)
        # scatter every block entry into P's values and q (sparse mat-vecs fixed at setup)
        P = self.P.data
        P[:] = self.P_base
        csr_matvec(*self._gn_P_scatter, self._gn_hess, P)
        csr_matvec(*self._gn_q_scatter, self._gn_grad, self.q)

    def _write_polar(self, polar) -> None:
        """The polar groups' blocks and gradients from ``PolarInputTerms``."""
        if polar.constants.shape != (3, self.horizon):
            raise DimensionError(
                f"PolarInputTerms.constants: expected shape (3, {self.horizon}), "
                f"got {polar.constants.shape}"
            )
        factors = self._polar_factors
        factors[:4] = polar.factors
        left, right, h_coef = self._polar_hess
        constant, factor, g_coef = self._polar_grad
        hess, grad = self._polar_out
        key = (polar.phi_weight, polar.dv_weight, polar.dphi_weight, polar.first_dphi)
        if self._polar_weights[0] != key:  # the weights rarely change
            w = np.array([key[0], key[1], key[2], key[2] if key[3] else 0.0])
            self._polar_weights = (key, h_coef @ w, g_coef @ w)
        _, h_weight, g_weight = self._polar_weights
        np.multiply(h_weight * factors.take(left), factors.take(right), out=hess)
        np.multiply(polar.constants.take(constant), g_weight * factors.take(factor), out=grad)

    def write_initial_state(self, q0: np.ndarray) -> None:
        """Equality q_0 = ``q0``, the measured state (eq. 4.8a)."""
        self._init_l[...] = q0
        self._init_u[...] = q0

    def write_dynamics(self, A: np.ndarray, B: np.ndarray, c: np.ndarray) -> None:
        """Rows q_{n+1} - A_n q_n - B_n u_n = c_n; ``A`` (N, nx, nx), ``B`` (N, nx, nu),
        ``c`` (N, nx)."""
        data = self.A.data
        data[self._a_index["dyn_A"]] = -A
        data[self._a_index["dyn_B"]] = -B
        self.l[self.dyn_rows] = c
        self.u[self.dyn_rows] = c

    def write_input_bounds(self, lower: np.ndarray, upper: np.ndarray) -> None:
        """Input bounds ``lower`` <= u_n <= ``upper``, (N, nu) each (eq. 4.8d and the trust
        region)."""
        self.l[self.input_rows] = lower
        self.u[self.input_rows] = upper

    def write_halfplanes(
        self,
        name: str,
        normal: np.ndarray,
        offset: np.ndarray,
        active: np.ndarray,
        price: np.ndarray | None = None,
    ) -> None:
        """Half-planes normal . p_k >= offset of class ``name``, slots x stages k = 1..N.

        Shapes: ``normal`` (slots, N, 2), ``offset`` (slots, N) m, ``active`` (slots, N)
        bool; inactive rows get an infinite lower bound and so constrain nothing.
        ``price`` (slots, N), when given, scales each soft row's L1 slack price (the
        give-way price); None keeps the configured price.
        """
        block = self.blocks[name]
        self._written_halfplanes.pop(name, None)  # ``write`` records what it wrote
        self.A.data[block.normal_index] = normal
        self._hp_l[name][...] = np.where(active, offset, -INF)
        if block.slack is not None and not (
            active is self._written_active.get(name) and not active.flags.writeable
        ):
            # the slack of an unused slot is pinned to zero instead of left free
            self._hp_slack_u[name][...] = np.where(active, INF, 0.0)
            self._written_active[name] = active
        if block.slack is not None and price is not None:  # after write_cost's reset of q
            self.q[block.slack] *= price

    def write_cost(
        self, goal: np.ndarray, heading_targets: np.ndarray | None, last_input: np.ndarray
    ) -> None:
        """Linear cost terms: tracking of ``goal`` (nx,) (eq. 4.6) and Delta u_0 against
        ``last_input`` (nu,) (eq. 4.9).

        ``heading_targets`` (N+1,) is the goal heading unwrapped next to each stage's
        linearisation heading, so the quadratic penalises the wrapped error.
        """
        q = self.q
        q[:] = self.q_base
        target = self._target
        target[:] = goal
        if heading_targets is not None:
            target[:, 2] = heading_targets
        np.multiply(self._minus_2w, target, out=q[self.state_slice].reshape(target.shape))
        u0 = self.input_slice.start
        np.multiply(self._minus_2e, last_input, out=q[u0 : u0 + self.nu])

    def origin_offset(self, position: np.ndarray) -> np.ndarray:
        """(n,) offset of z that moves every predicted position q_0..q_N by ``position``
        (x, y) in m; headings, inputs and slacks unchanged."""
        offset = np.zeros(self.n)
        offset[self.states[:, 0]] = position[0]
        offset[self.states[:, 1]] = position[1]
        return offset

    @contextmanager
    def shifted(self, offset: np.ndarray):
        """Inside the block q, l, u are those of the same QP in z' = z - ``offset`` (n,):
        q' = q + P offset, l' = l - A offset, u' = u - A offset (infinite bounds stay
        infinite); the buffers are restored afterwards."""
        saved = self.q.copy(), self.l.copy(), self.u.copy()
        self.q += self._hessian_matvec(offset)
        shift = self.matvec(offset)
        self.l -= np.where(self.l > -INF, shift, 0.0)
        self.u -= np.where(self.u < INF, shift, 0.0)
        try:
            yield
        finally:
            self.q[:], self.l[:], self.u[:] = saved

    def data_size(self) -> float:
        """The largest finite bound magnitude, max |l_i| and |u_i| over finite entries
        (row units: m for positions and half-planes); 0 with none."""
        size = 0.0
        for bound in (self.l, self.u):
            finite = np.abs(bound[np.abs(bound) < INF])
            if finite.size:
                size = max(size, float(finite.max()))
        return size

    def _hessian_matvec(self, z: np.ndarray) -> np.ndarray:
        """P z (n,) with the full symmetric P from its stored upper triangle."""
        P = self.P
        out = np.zeros(self.n)
        csc_matvec(self.n, self.n, P.indptr, P.indices, P.data, z, out)  # triu(P) z
        # the CSC arrays read as CSR are triu(P)'; the diagonal is in both
        csr_matvec(self.n, self.n, P.indptr, P.indices, P.data, z, out)
        diag = self._diagonal_column
        out[diag] -= P.data[self._diagonal_index] * z[diag]
        return out

    def matvec(self, z: np.ndarray) -> np.ndarray:
        """A ``z`` (m,) with the current values, without scipy's per-call overhead."""
        out = np.zeros(self.m)
        csc_matvec(self.m, self.n, self.A.indptr, self.A.indices, self.A.data, z, out)
        return out

    def reset_hessian(self) -> None:
        """Restore P to its constant part (before formation terms add to it)."""
        self.P.data[:] = self.P_base


def _csr_arrays(matrix) -> tuple:
    """indptr, indices and data of a CSR matrix, for ``csr_matvec``."""
    return matrix.indptr, matrix.indices, matrix.data


def _read_only(terms) -> bool:
    """Whether none of a ``HalfPlaneTerms``' arrays can change after it was written (a price
    is re-applied every step, after ``write_cost`` resets q)."""
    return terms.price is None and not (
        terms.normal.flags.writeable or terms.offset.flags.writeable or terms.active.flags.writeable
    )

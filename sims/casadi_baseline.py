"""The thesis's method with CasADi + IPOPT: the reference's NLP as a benchmark baseline.

The thesis solved each robot's nonlinear MPC with CasADi and IPOPT. ``CasadiController``
is ``ReferenceController`` (``sqp_formation.reference``) with only its NLP solve replaced:
gathering the neighbours and obstacles, the ``StepProblem``, the rows (``build_rows``,
with the same slacks and prices), the initial guess (the previous solution shifted one
step, untangled at rest), the acceptance check, the recovery solve, the fallback, the
safety layer and the ``StepResult`` are the reference's, so the two controllers solve the
same nonlinear program and differ only in the solver.

The NLP is written once per controller as a CasADi SX graph and handed to ``nlpsol`` with
IPOPT (exact Hessian, CasADi's default), as a CasADi user would make it fast:

- multiple shooting: w = [q_1..q_N, u_0..u_{N-1}, slacks], the dynamics q_{n+1} =
  f(q_n, u_n) (eq. 4.5) as equality constraints;
- cost: navigation (eq. 4.6, heading and phi wrapped by atan2(sin, cos)), effort (eq. 4.9
  against the last command), formation (eq. 4.14) for ``formation.max_neighbours`` slots,
  and l1 s + l2 s^2 per slack, every weight and reference a parameter;
- inequality rows in fixed slots per predicted step: ``circles`` rows sign ||p_n - c|| +
  const + s >= 0 (obstacles, robot circles, the formation band) and ``lines`` rows
  normal . p_n + const + s >= 0 (buffered robot half-planes, a soft map box), each with
  its own slack; the slot counts come from the configuration (obstacle and neighbour
  slots, as the QP's), and each step the reference's rows are written into them as
  parameters. A slot without a row gets a far-away centre, bounds (-inf, inf) and its
  slack fixed at 0 (IPOPT removes fixed variables), so it constrains nothing and costs
  nothing;
- per step only ``x0``, ``p``, ``lbx``/``ubx`` and ``lbg``/``ubg`` are set (and the
  shifted previous multipliers with ``warm_start_multipliers``) before the solver call.

Two rows of the reference that share a slack (a soft map box's lower and upper row, the
formation band's two sides) get one slack each here; both rows of a pair cannot be
violated at once, so the optimum is the same.

casadi is optional (``pip install 'sqp-formation[casadi]'``); without it the controller
raises a ``ConfigError`` naming ``baseline``.
"""

import functools
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from sqp_formation.config import ControllerConfig
from sqp_formation.errors import ConfigError, DimensionError
from sqp_formation.reference import ReferenceController
from sqp_formation.reference.initial_guess import untangle_rest
from sqp_formation.reference.rows import ConstraintRows, build_rows
from sqp_formation.reference.solve import NLPSolution, blas_threads
from sqp_formation.reference.step_problem import StepProblem
from sqp_formation.reference.transcriptions import MultipleShooting
from sqp_formation.status import SolveStatus
from sqp_formation.truth import Cost, make_cost

LOG = logging.getLogger(__name__)

FAR = 1e3
"""m: how far from q_0 an unused row slot's centre is put (its rows are unbounded)."""

IPOPT_STATUS = {
    "Solve_Succeeded": SolveStatus.SOLVED,
    "Solved_To_Acceptable_Level": SolveStatus.SOLVED_INACCURATE,
    "Infeasible_Problem_Detected": SolveStatus.PRIMAL_INFEASIBLE,
    "Maximum_Iterations_Exceeded": SolveStatus.MAX_ITER,
    "Maximum_CpuTime_Exceeded": SolveStatus.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": SolveStatus.TIME_LIMIT,
}
"""IPOPT's return status (``solver.stats()["return_status"]``) -> ``SolveStatus``, as the
reference maps cyipopt's codes; any other status is NUMERICAL_ERROR."""


def check_casadi():
    """The ``casadi`` module; ConfigError naming ``baseline`` when it is not installed."""
    try:
        import casadi
    except ImportError:
        raise ConfigError(
            "baseline",
            "'casadi' needs the casadi package, which is not installed "
            "(pip install 'sqp-formation[casadi]')",
        ) from None
    return casadi


@dataclass(frozen=True)
class CasadiSettings:
    """How the CasADi baseline calls IPOPT.

    Attributes
    ----------
    maxiter : IPOPT's ``max_iter``
    tol : IPOPT's ``tol`` (its scaled KKT error); ``acceptable_tol`` stays IPOPT's 1e-6
    warm_start_multipliers : also start from the previous solve's multipliers, shifted one
        step (``warm_start_init_point``, with ``mu_init``); False: primal warm start only
    mu_init : IPOPT's initial barrier parameter when warm-starting the multipliers
    linear_solver : IPOPT's ``linear_solver`` (``"mumps"`` ships with casadi)
    jit : compile the graph's functions (cost, constraints, their derivatives) to C at
        setup (CasADi's ``jit`` with the ``shell`` compiler: needs a C compiler, and
        takes seconds per graph); False evaluates them in CasADi's virtual machine
    blas_threads : threads the BLAS libraries numpy loaded may use during a solve
        (restored after); None leaves them alone
    """

    maxiter: int = 300
    tol: float = 1e-8
    warm_start_multipliers: bool = True
    mu_init: float = 1e-3
    linear_solver: str = "mumps"
    jit: bool = False
    blas_threads: int | None = 1

    def __post_init__(self):
        if not (isinstance(self.maxiter, int) and self.maxiter >= 1):
            raise ConfigError("maxiter", f"must be a positive integer, got {self.maxiter!r}")
        for name in ("tol", "mu_init"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(name, f"must be positive, got {value!r}")
        for name in ("warm_start_multipliers", "jit"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(name, f"expected true or false, got {getattr(self, name)!r}")
        threads = self.blas_threads
        if threads is not None and not (isinstance(threads, int) and threads >= 1):
            raise ConfigError("blas_threads", f"must be None or >= 1, got {threads!r}")

    def ipopt_options(self) -> dict:
        """The ``nlpsol`` options dict (CasADi's and, under ``"ipopt"``, IPOPT's)."""
        ipopt = {
            "print_level": 0,
            "sb": "yes",
            "max_iter": self.maxiter,
            "tol": self.tol,
            "linear_solver": self.linear_solver,
        }
        if self.warm_start_multipliers:
            ipopt.update(
                warm_start_init_point="yes",
                mu_init=self.mu_init,
                warm_start_bound_push=1e-6,
                warm_start_mult_bound_push=1e-6,
            )
        options = {"print_time": False, "error_on_fail": False, "ipopt": ipopt}
        if self.jit:
            options.update(jit=True, compiler="shell", jit_options={"flags": ["-O2"]})
        return options


@dataclass(frozen=True)
class RowSlots:
    """Fixed slot counts of the CasADi graph.

    Attributes
    ----------
    circles : circle rows per predicted step (obstacles, robot circles, formation band)
    lines : linear rows per predicted step (buffered robot half-planes, soft map box)
    formation : formation-neighbour slots of the cost (eq. 4.14)
    """

    circles: int
    lines: int
    formation: int

    @classmethod
    def from_config(cls, config: ControllerConfig) -> "RowSlots":
        """The most rows ``build_rows`` gives per step under ``config`` (multiple shooting:
        a hard map box is a variable bound, not a row).

        Parameters
        ----------
        config : the configuration (obstacle and neighbour slots, avoidance mode, map box,
            formation slots and band)
        """
        avoid, form = config.avoidance, config.formation
        circles = config.max_obstacles
        lines = 0
        if avoid.mode == "buffered":
            lines += avoid.slots
        elif avoid.mode in ("one_sided", "priority"):
            circles += avoid.slots
        if config.mpc.map_bounds is not None and config.relaxation.map.soft:
            lines += 4  # lower and upper row per coordinate
        if form.band is not None:
            circles += 2 * form.max_neighbours
        return cls(circles, lines, form.max_neighbours)

    @classmethod
    def fitted(cls, config: ControllerConfig, obstacles: int, robots: int) -> "RowSlots":
        """``from_config``'s slots cut to a scenario's ``obstacles`` and ``robots``: no
        more obstacle slots than obstacles, no more neighbour slots than other robots (a
        user writing the NLP for that scenario). A step that needs more rows grows the
        graph (``CasadiController``).

        Parameters
        ----------
        config : the configuration
        obstacles : obstacles in the scenario
        robots : robots in the scenario (this one included)
        """
        avoid = config.avoidance
        fitted = replace(
            config,
            max_obstacles=min(config.max_obstacles, obstacles),
            avoidance=replace(avoid, max_neighbours=min(avoid.max_neighbours, robots - 1)),
        )
        return cls.from_config(fitted)

    @classmethod
    def needed(cls, rows: ConstraintRows, formation: int) -> "RowSlots":
        """The slots one step's ``rows`` and ``formation`` neighbours need."""

        def most(stage):
            return int(np.bincount(stage).max()) if stage.size else 0

        return cls(most(rows.c_stage), most(rows.l_stage), formation)

    def covers(self, other: "RowSlots") -> bool:
        """Whether these slots hold ``other``'s rows."""
        return (
            self.circles >= other.circles
            and self.lines >= other.lines
            and self.formation >= other.formation
        )

    def union(self, other: "RowSlots") -> "RowSlots":
        """The smallest slots that cover both."""
        return RowSlots(
            max(self.circles, other.circles),
            max(self.lines, other.lines),
            max(self.formation, other.formation),
        )


def _slot_of(stage: np.ndarray, per_stage: int) -> np.ndarray:
    """Flat slot index n * per_stage + (rank of the row among the rows of its step n)."""
    order = np.argsort(stage, kind="stable")
    sorted_stage = stage[order]
    rank = np.empty_like(stage)
    rank[order] = np.arange(stage.size) - np.searchsorted(sorted_stage, sorted_stage)
    return stage * per_stage + rank


class CasadiProgram:
    """One robot's NLP as a CasADi ``nlpsol`` (IPOPT), built once; ``solve`` per step.

    The graph depends only on its arguments, so controllers with the same ones share it
    (``program``); its parameter buffer is rewritten by every ``solve``, so one program
    serves one thread.

    Parameters
    ----------
    horizon : N
    dt : sampling time (s)
    nx, nu : state and input dimensions (3, 3 polar; 2, 2 single integrator)
    slots : fixed row and formation slot counts
    settings : IPOPT's options

    Attributes
    ----------
    solver : the ``casadi.nlpsol`` function
    n, m : variables and constraints of the graph (dynamics first, then circle and line
        slots)
    """

    def __init__(
        self, horizon: int, dt: float, nx: int, nu: int, slots: RowSlots, settings: CasadiSettings
    ):
        ca = check_casadi()
        self.N = N = horizon
        self.nx, self.nu, self.slots, self.settings = nx, nu, slots, settings
        self.polar = nx == 3
        Kc, Kl, F = slots.circles, slots.lines, slots.formation
        sym = ca.SX.sym

        X = sym("X", nx, N)  # column n: q_{n+1}
        U = sym("U", nu, N)  # column n: u_n
        Sc = sym("Sc", Kc, N)  # circle slots' slacks, column n: step n+1
        Sl = sym("Sl", Kl, N)
        # parameters, each block a (rows, columns) matrix, flattened column-major
        blocks = {
            "q0": (nx, 1),
            "goal": (nx, 1),
            "W": (nx, N + 1),
            "R": (nu, 1),
            "E": (nu, N),
            "last": (nu, 1),
            "theirs": (2 * F, N),
            "heading": (F if self.polar else 0, N),
            "desired": (F, 1),
            "S0": (F, N),
            "S1": (F if self.polar else 0, N),
            "c_x": (Kc, N),
            "c_y": (Kc, N),
            "c_sign": (Kc, N),
            "c_const": (Kc, N),
            "c_l1": (Kc, N),
            "c_l2": (Kc, N),
            "l_nx": (Kl, N),
            "l_ny": (Kl, N),
            "l_const": (Kl, N),
            "l_l1": (Kl, N),
            "l_l2": (Kl, N),
        }
        P = {name: sym(name, *shape) for name, shape in blocks.items()}
        self._offsets, start = {}, 0
        for name, (r, c) in blocks.items():
            self._offsets[name] = (start, r, c)
            start += r * c
        self.np = start

        def wrap(a):
            return ca.atan2(ca.sin(a), ca.cos(a))

        Xall = ca.horzcat(P["q0"], X)  # q_0..q_N
        err = Xall - ca.repmat(P["goal"], 1, N + 1)
        if self.polar:
            err = ca.vertcat(err[:2, :], wrap(err[2, :]))
        f = ca.sum1(ca.sum2(P["W"] * err * err))
        Uw = ca.vertcat(U[0, :], wrap(U[1, :]), U[2, :]) if self.polar else U
        f += ca.sum1(ca.sum2(ca.repmat(P["R"], 1, N) * Uw * Uw))
        D = U - ca.horzcat(P["last"], U[:, :-1])
        if self.polar:
            D = ca.vertcat(D[0, :], wrap(D[1, :]), D[2, :])
        f += ca.sum1(ca.sum2(P["E"] * D * D))
        pos = X[:2, :]
        for j in range(F):  # eq. 4.14
            diff = pos - P["theirs"][2 * j : 2 * j + 2, :]
            gap = ca.sqrt(ca.sum1(diff * diff)) - P["desired"][j]
            f += ca.sum2(P["S0"][j, :] * gap * gap)
            if self.polar:
                turn = wrap(X[2, :] - P["heading"][j, :])
                f += ca.sum2(P["S1"][j, :] * turn * turn)
        f += ca.sum1(ca.sum2(P["c_l1"] * Sc + P["c_l2"] * Sc * Sc))
        f += ca.sum1(ca.sum2(P["l_l1"] * Sl + P["l_l2"] * Sl * Sl))

        previous = ca.horzcat(P["q0"], X[:, :-1])
        if self.polar:  # eq. 4.5
            psi = previous[2, :] + U[1, :]
            step = ca.vertcat(
                previous[0, :] + dt * U[0, :] * ca.cos(psi),
                previous[1, :] + dt * U[0, :] * ca.sin(psi),
                previous[2, :] + dt * U[2, :],
            )
        else:
            step = previous + dt * U
        rows = [ca.vec(X - step)]
        if Kc:
            dx = ca.repmat(pos[0, :], Kc, 1) - P["c_x"]
            dy = ca.repmat(pos[1, :], Kc, 1) - P["c_y"]
            rows.append(ca.vec(P["c_sign"] * ca.sqrt(dx * dx + dy * dy) + P["c_const"] + Sc))
        if Kl:
            along = P["l_nx"] * ca.repmat(pos[0, :], Kl, 1) + P["l_ny"] * ca.repmat(
                pos[1, :], Kl, 1
            )
            rows.append(ca.vec(along + P["l_const"] + Sl))
        w = ca.vertcat(ca.vec(X), ca.vec(U), ca.vec(Sc), ca.vec(Sl))
        p = ca.vertcat(*(ca.vec(P[name]) for name in blocks))
        g = ca.vertcat(*rows)
        self.nX, self.nU = N * nx, N * nu
        self.n, self.m = int(w.numel()), int(g.numel())
        self.solver = ca.nlpsol(
            "casadi_baseline", "ipopt", {"x": w, "p": p, "f": f, "g": g}, settings.ipopt_options()
        )
        self._functions = ca.Function("casadi_baseline_nlp", [w, p], [f, g])
        self._p = np.zeros(self.np)
        self._lbg = np.zeros(self.m)
        self._ubg = np.full(self.m, np.inf)
        self._ubg[: self.nX] = 0.0

    def _block(self, name: str) -> np.ndarray:
        """The parameter block ``name`` as a (columns, rows) view into the buffer: row n
        of the view is column n of the CasADi matrix (CasADi is column-major)."""
        start, r, c = self._offsets[name]
        return self._p[start : start + r * c].reshape(c, r)

    def solve(
        self,
        nlp: MultipleShooting,
        z0: np.ndarray,
        max_abs_value: float,
        residual_tolerance: float,
        multipliers: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[NLPSolution, tuple[np.ndarray, np.ndarray] | None]:
        """Solve the step's NLP ``nlp`` from ``z0`` and check the answer as the reference.

        Parameters
        ----------
        nlp : the reference's multiple-shooting NLP of this step (cost, rows, bounds)
        z0 : (nlp.n,) initial guess (``nlp.pack``)
        max_abs_value : a solution with a larger entry is NUMERICAL_ERROR
        residual_tolerance : largest violation of the NLP's constraints accepted
        multipliers : (lam_x (n,), lam_g (m,)) to warm-start from, or None

        Returns
        -------
        (the solution in the reference's variables ``nlp.unpack`` reads, the solver's
        multipliers (lam_x, lam_g) or None when it failed).
        """
        x0, lbx, ubx, row_slack, soft = self._write(nlp, z0)
        slot_soft = row_slack[soft]
        nXU = self.nX + self.nU
        args = {"x0": x0, "p": self._p, "lbx": lbx, "ubx": ubx, "lbg": self._lbg, "ubg": self._ubg}
        if multipliers is not None:
            args["lam_x0"], args["lam_g0"] = multipliers
        t0 = time.perf_counter()
        try:
            with blas_threads(self.settings.blas_threads):
                out = self.solver(**args)
        except RuntimeError:  # casadi raises for errors in the evaluation or the solver
            elapsed = time.perf_counter() - t0
            return NLPSolution(SolveStatus.SOLVER_ERROR, None, 0, elapsed), None
        elapsed = time.perf_counter() - t0
        stats = self.solver.stats()
        iterations = int(stats.get("iter_count", 0) or 0)
        status = IPOPT_STATUS.get(stats.get("return_status"), SolveStatus.NUMERICAL_ERROR)
        w = np.asarray(out["x"], dtype=float).ravel()
        if not np.all(np.isfinite(w)) or np.max(np.abs(w)) > max_abs_value:
            return NLPSolution(SolveStatus.NUMERICAL_ERROR, None, iterations, elapsed), None
        z = np.zeros(nlp.n)
        z[:nXU] = w[:nXU]
        if soft.any():  # a reference slack shared by two rows: the larger of their slacks
            slack_of_row = np.concatenate([nlp.rows.c_slack, nlp.rows.l_slack])
            np.maximum.at(z, nXU + slack_of_row[soft], w[slot_soft])
        if status.usable and nlp.violation(z) > residual_tolerance:
            status = SolveStatus.RESIDUAL_CHECK_FAILED
        lam = (
            np.asarray(out["lam_x"], dtype=float).ravel(),
            np.asarray(out["lam_g"], dtype=float).ravel(),
        )
        return NLPSolution(status, z, iterations, elapsed), lam if status.usable else None

    def _write(self, nlp: MultipleShooting, z: np.ndarray):
        """Write ``nlp``'s parameters, row bounds and variable bounds; map its point ``z``.

        Returns
        -------
        (x0 (n,) the graph's point of ``z``, lbx (n,), ubx (n,), each reference row's slot
        variable (C + L,), which reference rows are soft (C + L,) bool).
        """
        N, Kc = self.N, self.slots.circles
        rows = nlp.rows
        self._write_cost(nlp.state, nlp.cost)
        circle_slot, line_slot = self._write_rows(nlp.state, rows)
        nXU = self.nX + self.nU
        lbx, ubx = np.zeros(self.n), np.zeros(self.n)
        lbx[:nXU], ubx[:nXU] = nlp.lower[:nXU], nlp.upper[:nXU]
        x0 = np.zeros(self.n)
        x0[:nXU] = z[:nXU]
        slack_of_row = np.concatenate([rows.c_slack, rows.l_slack])
        row_slack = np.concatenate([nXU + circle_slot, nXU + N * Kc + line_slot])
        soft = slack_of_row >= 0
        ubx[row_slack[soft]] = np.inf  # unused slots and hard rows keep their slack at 0
        x0[row_slack[soft]] = z[nXU + slack_of_row[soft]]
        return x0, lbx, ubx, row_slack, soft

    def evaluate(
        self, nlp: MultipleShooting, z: np.ndarray
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """The graph's objective and constraints at the reference's point ``z``, in the
        reference's order: what ``nlp.objective``, ``nlp.dynamics`` and
        ``nlp.inequalities`` give there when no slack serves two rows (a shared slack is
        counted once per row here).

        Parameters
        ----------
        nlp : the reference's multiple-shooting NLP of a step
        z : (nlp.n,) a point in its variables

        Returns
        -------
        (objective, dynamics rows (nlp.nX,), inequality rows (nlp.m,)).
        """
        x, _, _, row_slack, _ = self._write(nlp, z)
        f, g = self._functions(x, self._p)
        g = np.asarray(g, dtype=float).ravel()
        # a row's slot has its slack at variable nX + nU + slot and its row at nX + slot
        return float(f), g[: self.nX], g[row_slack - self.nU]

    def _write_cost(self, state: np.ndarray, cost: Cost) -> None:
        """Write the step's cost weights and references into the parameter buffer."""
        block = self._block
        block("q0")[0] = state
        block("goal")[0] = cost.goal
        block("W")[:] = cost.W
        block("R")[0] = cost.R
        block("E")[:] = cost.E
        block("last")[0] = cost.last
        F = self.slots.formation
        if not F:
            return
        theirs = block("theirs").reshape(self.N, F, 2)
        theirs[:] = state[:2] + np.array([FAR, 0.0])  # unused slots: far away, weight 0
        S0, desired = block("S0"), block("desired")
        S0[:], desired[:] = 0.0, 0.0
        if self.polar:
            heading, S1 = block("heading"), block("S1")
            heading[:], S1[:] = 0.0, 0.0
        if cost.theirs is None:
            return
        used = cost.theirs.shape[0]
        if used > F:
            raise DimensionError(f"formation: {used} neighbours for {F} slots")
        finite = np.isfinite(cost.theirs).all(axis=-1)  # (used, N)
        far = state[:2] + np.array([FAR, 0.0])
        theirs[:, :used] = np.where(finite[..., None], cost.theirs, far).transpose(1, 0, 2)
        S0[:, :used] = np.where(finite, cost.S0, 0.0).T
        desired[0, :used] = cost.desired[:, 0]
        if self.polar:
            ok = finite & np.isfinite(cost.theirs_heading)
            heading[:, :used] = np.where(ok, cost.theirs_heading, 0.0).T
            S1[:, :used] = np.where(ok, cost.S1, 0.0).T

    def _write_rows(self, state: np.ndarray, rows: ConstraintRows):
        """Write the step's rows into their slots (parameters and ``lbg``).

        Returns
        -------
        (circle rows' flat slots (C,), line rows' flat slots (L,)), each n * slots + rank.
        """
        N, Kc, Kl = self.N, self.slots.circles, self.slots.lines
        block = self._block
        lbg = self._lbg[self.nX :]
        lbg[:] = -np.inf
        circle_slot = _slot_of(rows.c_stage, Kc) if Kc else np.zeros(0, dtype=int)
        line_slot = _slot_of(rows.l_stage, Kl) if Kl else np.zeros(0, dtype=int)
        if rows.c_stage.size and (Kc == 0 or np.any(circle_slot // Kc != rows.c_stage)):
            raise DimensionError(f"more circle rows in a step than its {Kc} slots")
        if rows.l_stage.size and (Kl == 0 or np.any(line_slot // Kl != rows.l_stage)):
            raise DimensionError(f"more linear rows in a step than its {Kl} slots")
        if Kc:  # flat index n * Kc + k is entry (n, k) of the (N, Kc) views
            cx, cy = block("c_x").reshape(-1), block("c_y").reshape(-1)
            sign, const = block("c_sign").reshape(-1), block("c_const").reshape(-1)
            l1, l2 = block("c_l1").reshape(-1), block("c_l2").reshape(-1)
            cx[:], cy[:], sign[:], const[:] = state[0] + FAR, state[1], 1.0, 0.0
            l1[:], l2[:] = 0.0, 0.0
            cx[circle_slot], cy[circle_slot] = rows.c_centre[:, 0], rows.c_centre[:, 1]
            sign[circle_slot], const[circle_slot] = rows.c_sign, rows.c_const
            soft = rows.c_slack >= 0
            l1[circle_slot[soft]] = rows.l1[rows.c_slack[soft]]
            l2[circle_slot[soft]] = rows.l2[rows.c_slack[soft]]
            lbg[circle_slot] = 0.0
        if Kl:
            nrm_x, nrm_y = block("l_nx").reshape(-1), block("l_ny").reshape(-1)
            const, l1, l2 = (block(name).reshape(-1) for name in ("l_const", "l_l1", "l_l2"))
            nrm_x[:], nrm_y[:], const[:], l1[:], l2[:] = 0.0, 0.0, 0.0, 0.0, 0.0
            nrm_x[line_slot], nrm_y[line_slot] = rows.l_normal[:, 0], rows.l_normal[:, 1]
            const[line_slot] = rows.l_const
            soft = rows.l_slack >= 0
            l1[line_slot[soft]] = rows.l1[rows.l_slack[soft]]
            l2[line_slot[soft]] = rows.l2[rows.l_slack[soft]]
            lbg[N * Kc + line_slot] = 0.0
        return circle_slot, line_slot

    def shifted(self, multipliers: tuple[np.ndarray, np.ndarray]):
        """The multipliers (lam_x, lam_g) of the previous solve shifted one step, as the
        primal guess is (each block's last step repeated)."""
        lam_x, lam_g = multipliers
        N, nx, nu, Kc, Kl = self.N, self.nx, self.nu, self.slots.circles, self.slots.lines

        def shift(v, width):
            v = v.reshape(N, width)
            return np.concatenate([v[1:], v[-1:]]).ravel()

        x_parts = np.split(lam_x, np.cumsum([N * nx, N * nu, N * Kc]))
        g_parts = np.split(lam_g, np.cumsum([N * nx, N * Kc]))
        widths_x, widths_g = (nx, nu, Kc, Kl), (nx, Kc, Kl)
        return (
            np.concatenate([shift(v, k) for v, k in zip(x_parts, widths_x, strict=True)]),
            np.concatenate([shift(v, k) for v, k in zip(g_parts, widths_g, strict=True)]),
        )


@functools.lru_cache(maxsize=16)
def program(
    horizon: int, dt: float, nx: int, nu: int, slots: RowSlots, settings: CasadiSettings
) -> CasadiProgram:
    """The ``CasadiProgram`` of these arguments, built on first use and then shared (the
    robots of a run, and the runs of a benchmark, build and compile it once).

    Parameters
    ----------
    horizon, dt, nx, nu, slots, settings : as ``CasadiProgram``
    """
    return CasadiProgram(horizon, dt, nx, nu, slots, settings)


class CasadiController(ReferenceController):
    """``ReferenceController`` whose NLP is solved by CasADi's IPOPT interface.

    Everything but the NLP solve is the reference's (``ReferenceController`` with
    ``transcription="multiple_shooting"``): the same problem, initial guess, acceptance
    check, recovery, fallback, safety layer and ``StepResult``. ``qp_iterations`` counts
    IPOPT's iterations, ``solver_time`` the wall time of the ``nlpsol`` call (s).

    Parameters
    ----------
    config : ControllerConfig, fixed for the controller's life
    goal : (nx,) goal state q_goal
    robot_id : this robot's id in the messages it sends
    backend : ignored (accepted so that a factory for ``SQPController`` fits)
    maxiter : IPOPT's iteration limit
    tol : IPOPT's ``tol``
    warm_start_multipliers : warm-start the multipliers too (``CasadiSettings``)
    jit : compile the graph to C at setup (``CasadiSettings``; needs a C compiler)
    blas_threads : threads the BLAS libraries may use during a solve; None leaves them
    slots : row and formation slots of the graph (default ``RowSlots.from_config``, the
        most any step can need); a step that needs more grows it, once

    Attributes
    ----------
    program : the ``CasadiProgram`` built at setup
    casadi_settings : its ``CasadiSettings``
    """

    def __init__(
        self,
        config: ControllerConfig,
        goal: Sequence[float],
        robot_id: int = 0,
        backend=None,
        *,
        maxiter: int = 300,
        tol: float = 1e-8,
        warm_start_multipliers: bool = True,
        jit: bool = False,
        blas_threads: int | None = 1,
        slots: RowSlots | None = None,
    ):
        self.casadi_settings = CasadiSettings(
            maxiter=maxiter,
            tol=tol,
            warm_start_multipliers=warm_start_multipliers,
            jit=jit,
            blas_threads=blas_threads,
        )
        check_casadi()
        super().__init__(
            config,
            goal,
            robot_id,
            backend,
            maxiter=maxiter,
            blas_threads=blas_threads,
            transcription="multiple_shooting",
        )
        self.program = self._program_for(slots or RowSlots.from_config(config))

    def _program_for(self, slots: RowSlots) -> CasadiProgram:
        mpc = self.config.mpc
        return program(mpc.horizon, mpc.dt, self.nx, self.nu, slots, self.casadi_settings)

    def reset(self) -> None:
        """Forget the plan (``ReferenceController.reset``) and the multipliers."""
        self._multipliers = None
        super().reset()

    def _solve(self, state, problem: StepProblem, X0, U0):
        """One NLP solve -> (status, states, inputs, iterations, solver time), as
        ``ReferenceController._solve`` with IPOPT through CasADi for SLSQP."""
        config = self.config
        cost = make_cost(config, self.goal, self._last_command, problem.formation)
        rows = build_rows(config, problem, state, self.nu)
        nlp = MultipleShooting(config, self.model, state, cost, rows)
        U0 = untangle_rest(cost, X0, U0, config.mpc.speed_floor)
        F = 0 if cost.theirs is None else cost.theirs.shape[0]
        needed = RowSlots.needed(rows, F)
        if not self.program.slots.covers(needed):  # a graph with more slots, from now on
            slots = self.program.slots.union(needed)
            LOG.info("robot %d: CasADi graph grown to %s", self.robot_id, slots)
            self.program, self._multipliers = self._program_for(slots), None
        warm = None
        if self.casadi_settings.warm_start_multipliers and self._multipliers is not None:
            warm = self.program.shifted(self._multipliers)
        solution, self._multipliers = self.program.solve(
            nlp,
            nlp.pack(X0, U0),
            config.solver.max_abs_value,
            config.solver.residual_tolerance,
            warm,
        )
        return self._unpacked(nlp, solution)


__all__ = [
    "IPOPT_STATUS",
    "CasadiController",
    "CasadiProgram",
    "CasadiSettings",
    "RowSlots",
    "check_casadi",
]

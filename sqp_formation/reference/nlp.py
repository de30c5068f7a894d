"""One step's NLP as dense functions of a decision vector z, for SLSQP or IPOPT.

z holds the variables of a transcription (``transcriptions``), then one slack s >= 0 per
soft row. The objective is the true cost (``truth.cost_terms``) plus l1 s + l2 s^2 per
slack; the inequality rows are ``rows.build_rows``'s. Everything is vectorised over the
horizon, with analytic gradients and Jacobians.
"""

import numpy as np

from sqp_formation.config import ControllerConfig
from sqp_formation.model import input_bounds
from sqp_formation.truth import Cost, cost_terms

from .rows import ConstraintRows


class NLP:
    """The part of one step's NLP that every transcription shares.

    A transcription (a subclass) decides which states are variables: it sets ``nX``
    before calling this constructor and provides ``unpack``, ``positions``,
    ``dynamics``, ``dynamics_jacobian``, ``inequality_jacobian`` and
    ``_decision_gradient``.

    Parameters
    ----------
    config : the configuration (horizon N, input bounds)
    model : the true model (``PolarKinematics`` or ``SingleIntegrator``)
    state : (nx,) measured state q_0
    cost : the step's true cost (``truth.make_cost``)
    rows : the step's inequality rows (``rows.build_rows``)

    Attributes
    ----------
    N, nx, nu : horizon, state and input dimensions
    nX, nU : number of state and input variables in z (nX = 0 when the states are
        eliminated)
    n, m : number of variables and of inequality rows
    lower, upper : (n,) variable bounds (+-inf where free); inputs within the model's
        bounds, phi free, slacks >= 0
    """

    nX: int = 0

    def __init__(
        self, config: ControllerConfig, model, state: np.ndarray, cost: Cost, rows: ConstraintRows
    ):
        self.config, self.model, self.state, self.cost, self.rows = (
            config,
            model,
            state,
            cost,
            rows,
        )
        self.N = N = config.mpc.horizon
        self.nx, self.nu = model.nx, model.nu
        nu = model.nu
        self.nU = N * nu
        self.n = self.nX + self.nU + rows.slacks
        self.m = rows.count
        lo, hi = np.full(self.n, -np.inf), np.full(self.n, np.inf)
        u_lo, u_hi = input_bounds(config, nu)
        if nu == 3:
            u_lo[1], u_hi[1] = -np.inf, np.inf  # phi is free
        lo[self.nX : self.nX + self.nU] = np.tile(u_lo, N)
        hi[self.nX : self.nX + self.nU] = np.tile(u_hi, N)
        lo[self.nX + self.nU :] = 0.0
        self.lower, self.upper = lo, hi
        self._slack_of_row = np.concatenate([rows.c_slack, rows.l_slack])
        self._soft = np.flatnonzero(self._slack_of_row >= 0)
        self._in_template = np.zeros((self.m, self.n))  # d rows / d slacks
        self._in_template[self._soft, self.nX + self.nU + self._slack_of_row[self._soft]] = 1.0

    # -- packing ---------------------------------------------------------------------------
    def pack(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """z from a plan, its slacks the least that are feasible.

        Parameters
        ----------
        X : (N+1, nx) states q_0..q_N (q_1..q_N are used when they are variables)
        U : (N, nu) the model's inputs
        """
        z = np.zeros(self.n)
        if self.nX:
            z[: self.nX] = X[1:].ravel()
        z[self.nX : self.nX + self.nU] = U.ravel()
        z = np.clip(z, self.lower, self.upper)
        if self.rows.slacks:
            short = -self._rows_without_slack(z)
            s = np.zeros(self.rows.slacks)
            soft = self._slack_of_row >= 0
            np.maximum.at(s, self._slack_of_row[soft], short[soft])
            z[self.nX + self.nU :] = s
        return z

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(states (N+1, nx), inputs (N, nu), slacks) of the decision vector ``z``."""
        raise NotImplementedError

    def positions(self, z: np.ndarray) -> np.ndarray:
        """(N, 2) predicted positions p_1..p_N of the decision vector ``z`` (m)."""
        raise NotImplementedError

    # -- objective -------------------------------------------------------------------------
    def objective(self, z: np.ndarray) -> float:
        """True cost plus the slacks' l1 s + l2 s^2 at ``z``."""
        X, U, s = self.unpack(z)
        value = cost_terms(self.cost, X, U, gradient=False)[0]
        return value + float(self.rows.l1 @ s + self.rows.l2 @ (s * s))

    def gradient(self, z: np.ndarray) -> np.ndarray:
        """(n,) gradient of ``objective`` at ``z``."""
        X, U, s = self.unpack(z)
        _, dX, dU = cost_terms(self.cost, X, U)
        g = np.empty(self.n)
        g[: self.nX + self.nU] = self._decision_gradient(dX, dU, U)
        g[self.nX + self.nU :] = self.rows.l1 + 2.0 * self.rows.l2 * s
        return g

    def _decision_gradient(self, dX: np.ndarray, dU: np.ndarray, U: np.ndarray) -> np.ndarray:
        """(nX + nU,) the cost's gradient in the transcription's variables."""
        raise NotImplementedError

    # -- constraints -----------------------------------------------------------------------
    def dynamics(self, z: np.ndarray) -> np.ndarray:
        """(nX,) equality rows q_{n+1} - f(q_n, u_n) at ``z`` (none when eliminated)."""
        raise NotImplementedError

    def dynamics_jacobian(self, z: np.ndarray) -> np.ndarray:
        """(nX, n) Jacobian of ``dynamics`` at ``z``."""
        raise NotImplementedError

    def _rows_without_slack(self, z: np.ndarray) -> np.ndarray:
        r = self.rows
        P = self.positions(z)
        d = P[r.c_stage] - r.c_centre
        circle = r.c_sign * np.hypot(d[:, 0], d[:, 1]) + r.c_const
        line = np.einsum("rk,rk->r", r.l_normal, P[r.l_stage]) + r.l_const
        return np.concatenate([circle, line])

    def inequalities(self, z: np.ndarray) -> np.ndarray:
        """(m,) the rows g(z) (with their slacks), feasible where >= 0, at ``z``."""
        g = self._rows_without_slack(z)
        soft = self._soft
        g[soft] += z[self.nX + self.nU + self._slack_of_row[soft]]
        return g

    def inequality_jacobian(self, z: np.ndarray) -> np.ndarray:
        """(m, n) Jacobian of ``inequalities`` at ``z``."""
        raise NotImplementedError

    def _position_gradients(self, P: np.ndarray) -> np.ndarray:
        """(m, 2) d row / d p_stage of every row at positions ``P`` (N, 2)."""
        r = self.rows
        grad = np.empty((self.m, 2))
        nc = r.c_stage.size
        if nc:
            d = P[r.c_stage] - r.c_centre
            dist = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
            grad[:nc] = (r.c_sign / dist)[:, None] * d
        grad[nc:] = r.l_normal
        return grad

    def violation(self, z: np.ndarray) -> float:
        """Largest violation of the NLP's constraints at ``z``: dynamics, rows, bounds."""
        worst = float(np.max(np.abs(self.dynamics(z)), initial=0.0))
        if self.m:
            worst = max(worst, float(np.max(-self.inequalities(z), initial=0.0)))
        bound = np.maximum(self.lower - z, z - self.upper)
        return max(worst, float(np.max(bound, initial=0.0)))


__all__ = ["NLP"]

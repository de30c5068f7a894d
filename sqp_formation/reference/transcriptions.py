"""The two transcriptions of the reference's NLP: which states are decision variables.

``MultipleShooting``: z = [q_1..q_N, u_0..u_{N-1}, slacks], the dynamics q_{n+1} =
f(q_n, u_n) (eq. 4.5, 4.8b, ``PolarKinematics.step`` exactly) as equality constraints, a
hard map box as bounds on the state variables. ``SingleShooting``: z = [u_0..u_{N-1},
slacks], the states rolled out from q_0 in closed form; no equality constraints, a hard
map box as rows. The same problem; SLSQP's dense subproblems are smaller with single
shooting.
"""

import numpy as np

from sqp_formation.config import ControllerConfig

from .nlp import NLP
from .rows import ConstraintRows, reach


class MultipleShooting(NLP):
    """One step's NLP with the states as variables.

    Parameters
    ----------
    config : the configuration (horizon N, input and map bounds, relaxation)
    model : the true model (``PolarKinematics`` or ``SingleIntegrator``)
    state : (nx,) measured state q_0
    cost : the step's true cost (``truth.make_cost``)
    rows : the step's inequality rows (``rows.build_rows`` without ``hard_map_rows``)
    """

    def __init__(self, config: ControllerConfig, model, state, cost, rows: ConstraintRows):
        N, nx, nu = config.mpc.horizon, model.nx, model.nu
        self.nX = N * nx
        super().__init__(config, model, state, cost, rows)
        mpc = config.mpc
        if mpc.map_bounds is not None and not config.relaxation.map.soft:
            Xlo = self.lower[: self.nX].reshape(N, nx)
            Xhi = self.upper[: self.nX].reshape(N, nx)
            _, reach_axis = reach(config, nu)
            for axis, (b_lo, b_hi) in enumerate(mpc.map_bounds):  # bounds in reach only
                Xlo[:, axis] = np.where(state[axis] - reach_axis < b_lo, b_lo, -np.inf)
                Xhi[:, axis] = np.where(state[axis] + reach_axis > b_hi, b_hi, np.inf)
        # dynamics Jacobian: identity on q_{n+1}, -A_n on q_n (n >= 1), -B_n on u_n
        self._eq_template = np.zeros((self.nX, self.n))
        self._eq_template[np.arange(self.nX), np.arange(self.nX)] = 1.0
        r = np.arange(self.nX).reshape(N, nx)
        self._rA = r[1:, :, None]
        self._cA = r[:-1, None, :]
        self._rB = r[:, :, None]
        self._cB = (self.nX + np.arange(self.nU).reshape(N, nu))[:, None, :]
        stages = np.concatenate([rows.c_stage, rows.l_stage])
        self._position_cols = stages[:, None] * nx + np.arange(2)  # (m, 2) columns of p

    def unpack(self, z: np.ndarray):
        """(states (N+1, nx), inputs (N, nu), slacks) of the decision vector ``z``."""
        X = np.vstack([self.state[None], z[: self.nX].reshape(self.N, self.nx)])
        U = z[self.nX : self.nX + self.nU].reshape(self.N, self.nu)
        return X, U, z[self.nX + self.nU :]

    def positions(self, z: np.ndarray) -> np.ndarray:
        """(N, 2) predicted positions p_1..p_N of the decision vector ``z`` (m)."""
        return z[: self.nX].reshape(self.N, self.nx)[:, :2]

    def _decision_gradient(self, dX, dU, U):
        return np.concatenate([dX[1:].ravel(), dU.ravel()])

    def dynamics(self, z: np.ndarray) -> np.ndarray:
        """(nX,) equality rows q_{n+1} - f(q_n, u_n) at ``z``."""
        X, U, _ = self.unpack(z)
        return (X[1:] - self.model.step(X[:-1], U)).ravel()

    def dynamics_jacobian(self, z: np.ndarray) -> np.ndarray:
        """(nX, n) Jacobian of ``dynamics`` at ``z``."""
        X, U, _ = self.unpack(z)
        A, B = self.model.jacobians(X[:-1], U)
        J = self._eq_template.copy()
        J[self._rA, self._cA] = -A[1:]
        J[self._rB, self._cB] = -B
        return J

    def inequality_jacobian(self, z: np.ndarray) -> np.ndarray:
        """(m, n) Jacobian of ``inequalities`` at ``z``."""
        J = self._in_template.copy()
        J[np.arange(self.m)[:, None], self._position_cols] = self._position_gradients(
            self.positions(z)
        )
        return J


class SingleShooting(NLP):
    """One step's NLP with the states eliminated by the rollout.

    The states are the model rolled out from q_0 (eq. 4.5, in closed form by cumulative
    sums) and their Jacobian dq_n/du_m is assembled densely, without loops over the
    horizon.

    Parameters
    ----------
    config : the configuration (horizon N, dt, input bounds, relaxation)
    model : the true model (``PolarKinematics`` or ``SingleIntegrator``)
    state : (nx,) measured state q_0
    cost : the step's true cost (``truth.make_cost``)
    rows : the step's inequality rows (``rows.build_rows`` with ``hard_map_rows``)
    """

    def __init__(self, config: ControllerConfig, model, state, cost, rows: ConstraintRows):
        super().__init__(config, model, state, cost, rows)
        self.dt = config.mpc.dt
        N = self.N
        self._before = np.arange(N + 1)[:, None] > np.arange(N)[None, :]  # (N+1, N): m < n
        self._stage = np.concatenate([rows.c_stage, rows.l_stage]) + 1  # state index

    def rollout(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """States (N+1, nx) rolled out from q_0 by the inputs ``U`` (N, nu), and the unit
        directions (N, 2) of motion (polar model; None for the single integrator)."""
        dt, q0 = self.dt, self.state
        X = np.empty((self.N + 1, self.nx))
        X[0] = q0
        if self.nu == 2:
            X[1:] = q0 + dt * np.cumsum(U, axis=0)
            return X, None
        X[1:, 2] = q0[2] + dt * np.cumsum(U[:, 2])
        psi = X[:-1, 2] + U[:, 1]
        e = np.column_stack([np.cos(psi), np.sin(psi)])
        X[1:, :2] = q0[:2] + dt * np.cumsum(U[:, :1] * e, axis=0)
        return X, e

    def state_jacobian(self, U: np.ndarray) -> np.ndarray:
        """dq_n/du_m, shape (N+1, nx, N, nu), at the inputs ``U`` (N, nu): nonzero for
        m < n."""
        N, nx, nu, dt = self.N, self.nx, self.nu, self.dt
        before = self._before
        J = np.zeros((N + 1, nx, N, nu))
        if nu == 2:
            J[:, 0, :, 0] = J[:, 1, :, 1] = dt * before
            return J
        _, e = self.rollout(U)
        side = np.column_stack([-e[:, 1], e[:, 0]])  # d e / d psi
        J[:, :2, :, 0] = dt * before[:, None, :] * e.T[None]
        J[:, :2, :, 1] = dt * before[:, None, :] * (U[:, 0:1] * side).T[None]
        # omega_k turns every later direction: dp_n/domega_k = dt (C_n - C_{k+1}), k < n
        C = np.zeros((N + 1, 2))
        C[1:] = np.cumsum(dt * U[:, 0:1] * side, axis=0)
        J[:, :2, :, 2] = dt * before[:, None, :] * (C[:, :, None] - C[1:].T[None])
        J[:, 2, :, 2] = dt * before
        return J

    def unpack(self, z: np.ndarray):
        """(states (N+1, nx), inputs (N, nu), slacks) of the decision vector ``z``."""
        U = z[: self.nU].reshape(self.N, self.nu)
        return self.rollout(U)[0], U, z[self.nU :]

    def positions(self, z: np.ndarray) -> np.ndarray:
        """(N, 2) predicted positions p_1..p_N of the decision vector ``z`` (m)."""
        return self.unpack(z)[0][1:, :2]

    def _decision_gradient(self, dX, dU, U):
        return (dU + np.einsum("ni,nimj->mj", dX, self.state_jacobian(U))).ravel()

    def dynamics(self, z: np.ndarray) -> np.ndarray:
        """No equality rows at ``z``: (0,)."""
        return np.zeros(0)

    def dynamics_jacobian(self, z: np.ndarray) -> np.ndarray:
        """No equality rows at ``z``: (0, n)."""
        return np.zeros((0, self.n))

    def inequality_jacobian(self, z: np.ndarray) -> np.ndarray:
        """(m, n) Jacobian of ``inequalities`` at ``z``."""
        X, U, _ = self.unpack(z)
        grad = self._position_gradients(X[1:, :2])  # d row / d p_stage
        dP = self.state_jacobian(U)[self._stage, :2]  # (m, 2, N, nu)
        J = self._in_template.copy()
        J[:, : self.nU] = np.einsum("rk,rkmj->rmj", grad, dP).reshape(self.m, self.nU)
        return J


NLP_CLASSES = {"multiple_shooting": MultipleShooting, "single_shooting": SingleShooting}
"""Transcription name -> NLP class."""

__all__ = ["NLP_CLASSES", "MultipleShooting", "SingleShooting"]

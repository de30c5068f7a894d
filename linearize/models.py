"""Discrete-time robot models (thesis §4.2) with analytic Jacobians.

Both models take a batch of states ``q`` of shape (..., nx) and inputs ``u`` of shape
(..., nu) and return arrays with the same leading shape, so a whole horizon is linearised in
one call.
"""

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PolarKinematics:
    """The thesis's kinematic model, eq. 4.5.

    State q = [x, y, theta] (m, m, rad); input u = [v, phi, omega]: speed (m/s), direction
    of the velocity relative to the heading (rad), yaw rate (rad/s).

    Parameters
    ----------
    dt : sampling time Delta T (s)
    nx, nu : state and input sizes (3, 3)
    name : the model's name in ``MPCConfig.model``
    """

    dt: float
    nx: int = 3
    nu: int = 3
    name: str = "polar"

    def step(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state f(q, u), eq. 4.5.

        Parameters
        ----------
        q : (..., 3) states [x, y, theta]
        u : (..., 3) inputs [v, phi, omega]

        Returns
        -------
        (..., 3) the states one step ``dt`` later
        """
        q = np.asarray(q, dtype=float)
        u = np.asarray(u, dtype=float)
        heading = q[..., 2] + u[..., 1]
        out = q.copy()
        out[..., 0] += self.dt * u[..., 0] * np.cos(heading)
        out[..., 1] += self.dt * u[..., 0] * np.sin(heading)
        out[..., 2] += self.dt * u[..., 2]
        return out

    def jacobians(
        self, q: np.ndarray, u: np.ndarray, speed_floor: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians A = df/dq, shape (..., 3, 3), and B = df/du, shape (..., 3, 3).

        Parameters
        ----------
        q : (..., 3) states [x, y, theta] to linearise at
        u : (..., 3) inputs [v, phi, omega] to linearise at
        speed_floor : float
            The model is singular at v = 0: the phi column of B and the theta column of A
            are proportional to v and vanish. With ``speed_floor > 0`` those two columns are
            evaluated at ``max(v, speed_floor)`` so that the linearised problem still sees
            that turning the velocity direction moves the robot. ``0`` gives the exact
            Jacobian.
        """
        q = np.asarray(q, dtype=float)
        u = np.asarray(u, dtype=float)
        lead = q.shape[:-1]
        heading = q[..., 2] + u[..., 1]
        c, s = np.cos(heading), np.sin(heading)
        v = u[..., 0]
        v_lin = np.maximum(v, speed_floor) if speed_floor > 0.0 else v
        dt = self.dt
        A = np.zeros((*lead, 3, 3))
        A[..., 0, 0] = A[..., 1, 1] = A[..., 2, 2] = 1.0
        A[..., 0, 2] = -dt * v_lin * s
        A[..., 1, 2] = dt * v_lin * c
        B = np.zeros((*lead, 3, 3))
        B[..., 0, 0] = dt * c
        B[..., 1, 0] = dt * s
        B[..., 0, 1] = -dt * v_lin * s
        B[..., 1, 1] = dt * v_lin * c
        B[..., 2, 2] = dt
        return A, B

    def velocity(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """World-frame velocity (m/s) of shape (..., 2).

        Parameters
        ----------
        q : (..., 3) states [x, y, theta]
        u : (..., 3) inputs [v, phi, omega]
        """
        heading = np.asarray(q)[..., 2] + np.asarray(u)[..., 1]
        v = np.asarray(u)[..., 0]
        return np.stack([v * np.cos(heading), v * np.sin(heading)], axis=-1)


@dataclass(frozen=True)
class _Integrator:
    """q+ = q + dt u with nx = nu: linear, so its Jacobians are constant."""

    dt: float

    def step(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state, shapes (..., nx) and (..., nx) -> (..., nx)."""
        return np.asarray(q, dtype=float) + self.dt * np.asarray(u, dtype=float)

    def jacobians(
        self, q: np.ndarray, u: np.ndarray, speed_floor: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Constant Jacobians A = I and B = dt I, each of shape (..., nx, nx)."""
        lead, n = np.asarray(q).shape[:-1], self.nx
        A = np.broadcast_to(np.eye(n), (*lead, n, n)).copy()
        B = np.broadcast_to(self.dt * np.eye(n), (*lead, n, n)).copy()
        return A, B


@dataclass(frozen=True)
class SingleIntegrator(_Integrator):
    """Single integrator, eq. 4.1: q = [x, y] (m), u = [u_x, u_y] (m/s), q+ = q + dt u.

    Parameters
    ----------
    dt : sampling time Delta T (s)
    nx, nu : state and input sizes (2, 2)
    name : the model's name in ``MPCConfig.model``
    """

    nx: int = 2
    nu: int = 2
    name: str = "single_integrator"

    def velocity(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """World-frame velocity (m/s) of shape (..., 2): the input ``u`` (..., 2) itself.

        Parameters
        ----------
        q : (..., 2) states [x, y] (unused: the velocity does not depend on them)
        u : (..., 2) inputs [u_x, u_y] (m/s)
        """
        return np.asarray(u, dtype=float).copy()


@dataclass(frozen=True)
class WorldVelocityKinematics(_Integrator):
    """Eq. 4.5 in the world-velocity parametrisation: q+ = q + dt w, w = [a, b, omega].

    The convex controller's internal model for the polar robot (see
    ``linearize.parametrisation``): linear, so its Jacobians are constant.

    Parameters
    ----------
    dt : sampling time Delta T (s)
    nx, nu : state and input sizes (3, 3)
    name : ``"world_velocity"``
    """

    nx: int = 3
    nu: int = 3
    name: str = "world_velocity"

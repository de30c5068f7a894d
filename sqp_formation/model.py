"""The robot models a controller is configured with, and the bounds of their inputs."""

import numpy as np

from linearize import PolarKinematics, SingleIntegrator
from sqp_formation.config import ControllerConfig


def make_model(config: ControllerConfig):
    """The true discrete model named by ``config.mpc.model``.

    Parameters
    ----------
    config : the controller's configuration (``mpc.model`` and ``mpc.dt`` are read)

    Returns
    -------
    ``PolarKinematics`` (eq. 4.5) or ``SingleIntegrator`` (eq. 4.1) at ``mpc.dt``
    """
    if config.mpc.model == "polar":
        return PolarKinematics(dt=config.mpc.dt)
    return SingleIntegrator(dt=config.mpc.dt)


def input_bounds(config: ControllerConfig, nu: int) -> tuple[np.ndarray, np.ndarray]:
    """Bounds (nu,) of the model's own inputs (eq. 4.8d): [v, phi, omega] or [u_x, u_y].

    Parameters
    ----------
    config : the controller's configuration (``mpc.v_max``, ``mpc.omega_max``)
    nu : input size: 3 for the polar model, 2 for the single integrator

    Returns
    -------
    lower, upper : (nu,) in m/s, rad and rad/s; phi within [-pi, pi]
    """
    mpc = config.mpc
    if nu == 3:
        return np.array([0.0, -np.pi, -mpc.omega_max]), np.array([mpc.v_max, np.pi, mpc.omega_max])
    return np.full(2, -mpc.v_max), np.full(2, mpc.v_max)

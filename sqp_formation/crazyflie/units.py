"""Unit conversions between the controller's model and the Crazyflie firmware.

The controller's state is (x, y, theta) in m, m, rad and its polar input (v, phi, omega)
in m/s, rad, rad/s (thesis eq. 4.5); the Crazyflie logs ``stateEstimate.yaw`` in degrees
and ``send_velocity_world_setpoint`` takes its yaw rate in degrees/s.
"""

import math

import numpy as np


def yaw_to_theta(yaw_deg: float) -> float:
    """Heading theta (rad, wrapped to [-pi, pi]) of a logged yaw ``yaw_deg`` (degrees)."""
    return math.remainder(math.radians(yaw_deg), 2.0 * math.pi)


def yaw_rate_to_firmware(omega: float) -> float:
    """A yaw rate of ``omega`` rad/s in the firmware's degrees/s."""
    return math.degrees(omega)


def command_to_world_velocity(state, command) -> tuple[float, float, float]:
    """World-frame velocity setpoint of a model input.

    Parameters
    ----------
    state : (3,) x, y, theta (m, m, rad), or (2,) x, y for the single integrator
    command : (3,) v, phi, omega (m/s, rad, rad/s), eq. 4.5: the velocity points at
        theta + phi; or (2,) u_x, u_y (m/s)

    Returns
    -------
    vx, vy : world-frame velocity (m/s)
    yaw_rate : rad/s (0 for the single integrator)
    """
    u = np.asarray(command, dtype=float)
    if u.shape == (2,):
        return float(u[0]), float(u[1]), 0.0
    heading = float(np.asarray(state, dtype=float)[2]) + u[1]
    return float(u[0] * math.cos(heading)), float(u[0] * math.sin(heading)), float(u[2])

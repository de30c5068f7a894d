"""Circular obstacles, static or moving at constant velocity."""

from dataclasses import dataclass

import numpy as np

from sqp_formation.config import _LENGTH, MAX_LENGTH
from sqp_formation.errors import ConfigError
from sqp_formation.validation import positive, vector


@dataclass(frozen=True)
class Obstacle:
    """A circular obstacle.

    Attributes
    ----------
    position : (x, y) of the centre now (m)
    radius : r_obstacle (m), at most ``config.MAX_LENGTH``
    velocity : (vx, vy) (m/s); the controller predicts the centre over its horizon at this
        constant velocity (the thesis froze moving obstacles at every step)

    Each is given as Python or numpy real numbers (a pair as a sequence or a 1-D array) and
    kept as floats.
    """

    position: tuple[float, float]
    radius: float
    velocity: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        object.__setattr__(self, "position", vector("position", self.position, 2))
        object.__setattr__(self, "velocity", vector("velocity", self.velocity, 2))
        radius = positive("radius", self.radius, maximum=MAX_LENGTH, why=_LENGTH)
        object.__setattr__(self, "radius", radius)

    def at(self, dt: float) -> "Obstacle":
        """The same obstacle ``dt`` seconds later (s), moved at its constant velocity."""
        p = np.add(self.position, np.multiply(self.velocity, dt))
        return Obstacle((float(p[0]), float(p[1])), self.radius, self.velocity)


def obstacle_arrays(obstacles) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stack ``obstacles`` (K ``Obstacle`` objects) into centres (K, 2) in m, velocities
    (K, 2) in m/s and radii (K,) in m; anything but an ``Obstacle`` is a ConfigError."""
    obstacles = list(obstacles)
    if not obstacles:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
    for i, ob in enumerate(obstacles):
        if not isinstance(ob, Obstacle):
            raise ConfigError(f"obstacles[{i}]", f"expected an Obstacle, got {type(ob).__name__}")
    # one array built from Python floats, then split: rows [x, y, vx, vy, r]
    table = np.array([(*ob.position, *ob.velocity, ob.radius) for ob in obstacles], dtype=float)
    return table[:, :2], table[:, 2:4], table[:, 4]


def predict_centres(centres: np.ndarray, velocities: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Constant-velocity prediction of obstacle centres.

    Parameters
    ----------
    centres : (K, 2) centres now (m)
    velocities : (K, 2) velocities (m/s)
    times : (T,) times ahead (s)

    Returns
    -------
    (K, T, 2) predicted centres (m).
    """
    return centres[:, None, :] + velocities[:, None, :] * np.asarray(times)[None, :, None]

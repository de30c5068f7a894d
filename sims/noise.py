"""Process noise at the thesis's levels SNR = 0, 1, 2 (§5.1), defined here precisely.

Level L adds independent Gaussian noise to the velocity the robot actually flies during a
control period: N(0, (L * 0.05 m/s)^2) on each world-frame velocity component and, for the
polar robot, N(0, (L * 0.05 rad/s)^2) on the yaw rate. So level 1 is a 0.05 m/s (6 % of
v_max) disturbance per axis and level 2 twice that; level 0 is noise-free. The draws come
from ``numpy.random.default_rng(seed)``: a run is reproducible from (level, seed).
"""

from dataclasses import dataclass

import numpy as np

from sqp_formation.errors import ConfigError

SIGMA_VELOCITY = 0.05  # m/s per level
SIGMA_YAW_RATE = 0.05  # rad/s per level
LEVELS = (0, 1, 2)


@dataclass
class ProcessNoise:
    """Seeded velocity noise; ``displacement(dt, M, nx)`` is what to add to the states."""

    level: int = 0
    seed: int = 0

    def __post_init__(self):
        if isinstance(self.level, bool) or self.level not in LEVELS:
            raise ConfigError("noise", f"must be one of {list(LEVELS)}, got {self.level!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError("seed", f"must be a non-negative integer, got {self.seed!r}")
        self._rng = np.random.default_rng(self.seed)

    def displacement(self, dt: float, robots: int, nx: int) -> np.ndarray:
        """(robots, nx) state change caused by the noise over one period of ``dt`` s."""
        if self.level == 0:
            return np.zeros((robots, nx))
        sigma = np.full(nx, SIGMA_VELOCITY * self.level)
        if nx == 3:
            sigma[2] = SIGMA_YAW_RATE * self.level
        return dt * sigma * self._rng.standard_normal((robots, nx))

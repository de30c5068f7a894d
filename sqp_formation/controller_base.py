"""What every per-robot controller here shares: goal, formation neighbours, input checks.

``SQPController`` (convex) and ``ReferenceController`` (nonlinear) both derive from it, so
the simulator and ``compare`` can drive either. A subclass sets ``config``, ``robot_id``,
``nx``, ``nu``, ``polar``, ``u_min``, ``u_max``, ``horizon``, ``_last_command``, ``_sent``
and ``_formation``.
"""

from collections.abc import Sequence

import numpy as np

from sqp_formation.errors import ConfigError, DimensionError
from sqp_formation.neighbours import NeighbourPlans, gather_neighbours


class ControllerBase:
    """Goal, formation neighbours and the checks on states and commands."""

    def set_goal(self, goal: Sequence[float]) -> None:
        """Change the goal state.

        Parameters
        ----------
        goal : (nx,) goal state q_goal: (x, y, theta) in m, m, rad, or (x, y)
        """
        goal = np.asarray(goal, dtype=float)
        if goal.shape != (self.nx,) or not np.all(np.isfinite(goal)):
            raise DimensionError(f"goal: expected {self.nx} finite numbers, got {goal!r}")
        self.goal = goal

    def set_formation(self, neighbours: dict[int, float]) -> None:
        """Set the formation neighbours.

        Formation neighbours are always communicated with and avoided, whatever the
        communication radius.

        Parameters
        ----------
        neighbours : sender id -> desired distance d_bar_ij (m); {} for none; at most
            ``formation.max_neighbours`` entries
        """
        F = self.config.formation.max_neighbours
        if len(neighbours) > F:
            raise ConfigError(
                "formation.max_neighbours",
                f"{len(neighbours)} formation neighbours but only {F} slots",
            )
        for j, d in neighbours.items():
            if int(j) == self.robot_id:
                raise ConfigError("formation", f"robot {j} cannot be its own neighbour")
            if not (np.isfinite(d) and d > 0):
                raise ConfigError("formation", f"desired distance to robot {j} must be positive")
        self._formation = {int(j): float(d) for j, d in neighbours.items()}

    @property
    def formation(self) -> dict[int, float]:
        """Formation neighbours in force: sender id -> desired distance d_ij (m), a copy."""
        return dict(self._formation)

    def _check_state(self, state) -> np.ndarray:
        state = np.asarray(state, dtype=float)
        if state.shape != (self.nx,) or not np.isfinite(state).all():
            raise DimensionError(f"state: expected {self.nx} finite numbers, got {state!r}")
        return state

    def _nearest(self, state, centres, radii) -> np.ndarray:
        """Indices of the obstacles given a slot: all, or the nearest ``max_obstacles``."""
        S = self.config.max_obstacles
        if centres.shape[0] <= S:
            return np.arange(centres.shape[0])
        gap = np.hypot(*(centres - state[:2]).T) - radii
        return np.sort(np.argpartition(gap, S - 1)[:S])

    def _neighbours(self, state, messages, k: int) -> NeighbourPlans:
        """The neighbours' plans aligned to my horizon at step ``k`` (formation neighbours
        always included), against the plan I shared last."""
        return gather_neighbours(
            self.config.avoidance,
            self.robot_id,
            state,
            self._sent,
            messages,
            k,
            self.horizon,
            always=self._formation,
        )

    def _safe_command(self, u: np.ndarray) -> np.ndarray:
        """Clip to the input bounds; a non-finite command becomes braking."""
        if not np.isfinite(u).all():
            u = np.zeros(self.nu)
            if self.polar:
                u[1] = self._last_command[1]
        return np.minimum(np.maximum(u, self.u_min), self.u_max)  # np.clip, faster

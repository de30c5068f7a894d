"""Everything a closed-loop run records, as arrays (the input of metrics and figures)."""

from dataclasses import dataclass

import numpy as np

#: the controller's softenable constraint classes, the last axis of ``RunLog.slack`` and
#: ``RunLog.multipliers`` (``StepResult.slack`` / ``StepResult.multipliers`` keys)
QP_CLASSES = ("obstacle", "robot", "map", "formation")


@dataclass(frozen=True)
class FormationPhase:
    """The formation graph from ``start`` (s) on: edges (E, 2) robot ids, lengths (E,) m."""

    start: float
    edges: np.ndarray
    lengths: np.ndarray


@dataclass(frozen=True)
class RunLog:
    """A closed-loop simulation of M robots over T control steps.

    Attributes
    ----------
    name : scenario name
    dt : control period (s)
    times : (T+1,) time of each recorded state (s)
    states : (T+1, M, nx) true states
    commands : (T, M, nu) applied inputs
    plans : (T, M, N+1, nx) predicted plan of every robot at every step
    goals : (M, nx)
    obstacle_centres : (T+1, K, 2) obstacle centres at each recorded time (m)
    obstacle_radii : (K,) (m)
    robot_radius, safety_radius : r_robot and r_safety (m)
    step_time, solver_time : (T, M) control-step wall time and OSQP time (s)
    fallbacks : (T, M) bool, the step used the fallback
    statuses : (T, M) status strings
    reached_step : index into ``times`` when all robots were first within the goal
        tolerance, or None
    map_bounds : ((x_min, x_max), (y_min, y_max)) or None
    shared_indices : prediction indices each robot shares (its sharing policy)
    shared_packages, message_bytes : size of one message, in states and in bytes
    noise_level, seed : the process noise of the run (``sims.noise``)
    active : (T+1, M) bool, robots still in the run (a removed robot leaves)
    formation : the formation graph's phases (a new one at every event)
    stalled_step : index into ``times`` where an unreached run was ended for lack of
        progress (``simulate(stall_timeout_s=...)``), or None
    slack : (T, M, 4) summed slack (m) of each class of ``QP_CLASSES`` in the solution a
        robot used (``StepResult.slack``); NaN where the class is hard or absent, after a
        fallback and for robots that did not run; None when not recorded
    multipliers : (T, M, 4) largest multiplier |y| of each class's rows in the solution
        used (``StepResult.multipliers``, cost units per m); NaN likewise; None when not
        recorded
    infeasible_qps : (T, M) QPs of the step reported primal infeasible; None when not
        recorded
    relaxation_modes : ``"hard"`` or ``"soft"`` per class of ``QP_CLASSES``, or None
    v_max : the speed bound (m/s) the commands must respect, or None when unknown
    formation_band : ``FormationConfig.band`` (m), or None when the band is not a
        constraint
    step_time, solver_time are flattened over the robot-steps that ran (removed robots
    do not run)
    """

    name: str
    dt: float
    times: np.ndarray
    states: np.ndarray
    commands: np.ndarray
    plans: np.ndarray
    goals: np.ndarray
    obstacle_centres: np.ndarray
    obstacle_radii: np.ndarray
    robot_radius: float
    safety_radius: float
    step_time: np.ndarray
    solver_time: np.ndarray
    fallbacks: np.ndarray
    statuses: np.ndarray
    reached_step: int | None
    map_bounds: tuple | None = None
    shared_indices: np.ndarray | None = None
    shared_packages: int = 0
    message_bytes: int = 0
    noise_level: int = 0
    seed: int = 0
    solver: str = "osqp"
    active: np.ndarray | None = None
    formation: tuple[FormationPhase, ...] = ()
    stalled_step: int | None = None
    slack: np.ndarray | None = None
    multipliers: np.ndarray | None = None
    infeasible_qps: np.ndarray | None = None
    relaxation_modes: tuple[str, ...] | None = None
    v_max: float | None = None
    formation_band: float | None = None

    @property
    def n_robots(self) -> int:
        return self.states.shape[1]

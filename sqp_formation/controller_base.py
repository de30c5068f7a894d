"""What every per-robot controller here shares: set-up, plan memory, goal, formation
neighbours, the checks on states and commands, the braking fallback and the message.

``SQPController`` (convex), ``ReferenceController`` (nonlinear) and ``BVCController``
(baseline) derive from it, so the simulator, ``compare`` and the runtime drive any of them.
A subclass calls ``_setup`` first and extends ``reset``.
"""

from collections.abc import Iterable, Sequence

import numpy as np

from linearize import WorldVelocityKinematics
from sqp_formation.config import ControllerConfig
from sqp_formation.errors import ConfigError, DimensionError
from sqp_formation.messages import MessageBatch, PlanMessage, SharingPolicy, make_message
from sqp_formation.model import input_bounds, make_model
from sqp_formation.neighbours import NeighbourPlans, gather_neighbours
from sqp_formation.obstacles import Obstacle
from sqp_formation.validation import all_finite, finite_number, integer, real_array, shown

MAX_ROBOT_ID = 2**16 - 1
"""Largest robot id (a message's ``sender`` is a u16)."""
MAX_STEP = 2**32 - 1
"""Largest control step k (a message's ``step`` is a u32)."""


def _robot_id(field: str, value) -> int:
    """``value`` as a robot id: an int (Python's or numpy's) 0 .. ``MAX_ROBOT_ID``, as a
    message's sender is (a u16), or a ConfigError naming ``field``: "1", 1.9 or True is
    no id."""
    return integer(field, value, minimum=0, maximum=MAX_ROBOT_ID)


class ControllerBase:
    """Set-up, plan memory, goal, formation neighbours, checks, fallback and message.

    Attributes
    ----------
    config : ControllerConfig, fixed for the controller's life
    robot_id : this robot's id in the messages it sends
    model : the true model (``PolarKinematics`` or ``SingleIntegrator``)
    polar : the model is the thesis's polar robot (eq. 4.5)
    internal : the linear model in the world-velocity inputs [a, b, omega] (polar robot;
        else the model itself), in which plans are re-predicted
    nx, nu, horizon : state and input dimensions, the horizon N
    u_min, u_max : (nu,) bounds of the model's inputs; every command lies within them
    prediction_times : (N,) dt * (1..N) (s), the times ahead that obstacles and
        neighbours' plans are aligned to (read-only)
    safety : the safety layer on the applied command (``safety.SafetyLayer``), set by a
        subclass that runs it (``_layered``); None here
    """

    def _setup(self, config: ControllerConfig, robot_id: int) -> None:
        """Fill in the attributes every controller has (called first by ``__init__``)."""
        self.config = config
        self.robot_id = _robot_id("robot_id", robot_id)
        mpc = config.mpc
        self.model = make_model(config)
        self.polar = mpc.model == "polar"
        self.internal = WorldVelocityKinematics(mpc.dt) if self.polar else self.model
        self.nx, self.nu = self.model.nx, self.model.nu
        self.horizon = mpc.horizon
        self.u_min, self.u_max = input_bounds(config, self.nu)
        # my prediction times dt * (1..N) (s), where obstacles and neighbours are aligned
        self.prediction_times = mpc.dt * np.arange(1, mpc.horizon + 1)
        self.prediction_times.setflags(write=False)
        self.safety = None

    def reset(self) -> None:
        """Forget the plan, the last applied input, the message sent, the step count, the
        formation neighbours and the safety layer's first step."""
        self._states: np.ndarray | None = None  # (N+1, nx)
        self._inputs: np.ndarray | None = None  # (N, nu), as the subclass keeps them
        self._last_command = np.zeros(self.nu)
        self._sent: PlanMessage | None = None
        self._k = 0
        self._formation: dict[int, float] = {}
        if self.safety is not None:  # a new run: nobody has been heard yet
            self.safety.reset()

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The current plan: states (N+1, nx) and the model's inputs (N, nu), or None."""
        if self._states is None:
            return None
        return self._states, self._model_inputs(self._states, self._inputs)

    def _model_inputs(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """The plan's inputs (N, nu) as the model's inputs (a copy); a subclass that keeps
        other inputs converts them."""
        return inputs.copy()

    def set_goal(self, goal: Sequence[float]) -> None:
        """Change the goal state.

        Parameters
        ----------
        goal : (nx,) goal state q_goal: (x, y, theta) in m, m, rad, or (x, y)
        """
        self.goal = self._vector("goal", goal)

    def set_formation(self, neighbours: dict[int, float]) -> None:
        """Set the formation neighbours.

        Formation neighbours are always communicated with and avoided, whatever the
        communication radius.

        Parameters
        ----------
        neighbours : sender id (an int 0 .. ``MAX_ROBOT_ID``) -> desired distance d_bar_ij
            (m); {} for none; at most ``formation.max_neighbours`` entries
        """
        F = self.config.formation.max_neighbours
        if len(neighbours) > F:
            raise ConfigError(
                "formation.max_neighbours",
                f"{len(neighbours)} formation neighbours but only {F} slots",
            )
        formation = {}
        for j, d in neighbours.items():
            j = _robot_id(f"formation[{j!r}]", j)
            if j == self.robot_id:
                raise ConfigError("formation", f"robot {j} cannot be its own neighbour")
            d = finite_number(f"formation[{j}]", d)
            if not d > 0:
                raise ConfigError(f"formation[{j}]", f"desired distance must be positive, got {d}")
            formation[j] = d
        self._formation = formation

    @property
    def formation(self) -> dict[int, float]:
        """Formation neighbours in force: sender id -> desired distance d_ij (m), a copy."""
        return dict(self._formation)

    def _check_state(self, state) -> np.ndarray:
        """``state`` as a float array (nx,), or a DimensionError if it is not nx finite
        numbers."""
        return self._vector("state", state)

    def _vector(self, name: str, value) -> np.ndarray:
        """``value`` as a float array (nx,), or a DimensionError naming ``name`` if it is
        not nx finite real numbers (Python's or numpy's integers and floats; a bool, a
        complex number or a string is refused, not converted)."""
        array = real_array(value)
        if array is None:
            raise DimensionError(
                f"{name}: expected {self.nx} finite real numbers, got {shown(value)}"
            )
        array = np.asarray(array, dtype=float)
        if array.shape != (self.nx,) or not all_finite(array):
            raise DimensionError(
                f"{name}: expected {self.nx} finite real numbers, got {shown(array)}"
            )
        return array

    def _step_index(self, k) -> int:
        """The control step ``k`` as an int in 0..``MAX_STEP`` (the controller's own count
        when None), or a ConfigError naming ``k``."""
        if k is None:
            return self._k
        return integer("k", k, 0, MAX_STEP)

    @staticmethod
    def _received(obstacles, messages) -> tuple[Sequence[Obstacle], Sequence[PlanMessage]]:
        """A step's ``obstacles`` and ``messages`` as sequences, read once: an iterator
        (a generator) is materialised here, so every part of the step sees all of it.

        Raises
        ------
        ConfigError : either is not an iterable of ``Obstacle`` / ``PlanMessage`` objects
            (naming ``obstacles``, ``messages`` or ``messages[i]``; the obstacles' entries
            are checked by ``obstacles.obstacle_arrays``)
        """
        if isinstance(obstacles, Obstacle | str) or not isinstance(obstacles, Iterable):
            raise ConfigError(
                "obstacles", f"expected a list of Obstacle objects, got {type(obstacles).__name__}"
            )
        if not isinstance(obstacles, Sequence):
            obstacles = tuple(obstacles)
        if isinstance(messages, MessageBatch):  # stacked from PlanMessage objects
            return obstacles, messages
        if isinstance(messages, PlanMessage | str) or not isinstance(messages, Iterable):
            raise ConfigError(
                "messages", f"expected a list of PlanMessage objects, got {type(messages).__name__}"
            )
        if not isinstance(messages, Sequence):
            messages = tuple(messages)
        for i, m in enumerate(messages):
            if not isinstance(m, PlanMessage):
                raise ConfigError(
                    f"messages[{i}]", f"expected a PlanMessage, got {type(m).__name__}"
                )
        return obstacles, messages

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

    def _braking_plan(self, state, previous: np.ndarray | None):
        """The fallback: ``previous`` internal inputs (N, nu) shifted one step with a
        braking tail, re-predicted from the measured ``state``; braking when none is left.

        Returns (kind ``"shifted_plan"`` or ``"brake"``, states (N+1, nx), internal inputs
        (N, nu)).
        """
        N = self.horizon
        if previous is None:
            inputs = np.zeros((N, self.nu))
            kind = "brake"
        else:
            inputs = np.concatenate([previous[1:], np.zeros((1, self.nu))])
            kind = "shifted_plan" if np.any(inputs) else "brake"
        return kind, self._fly(self.internal, state, inputs), inputs

    def _fly(self, model, state, inputs: np.ndarray) -> np.ndarray:
        """States (N+1, nx) of ``inputs`` (N, nu) flown by ``model`` (``internal`` or the
        true ``model``) from the measured ``state``."""
        states = np.empty((inputs.shape[0] + 1, self.nx))
        states[0] = state
        for n in range(inputs.shape[0]):
            states[n + 1] = model.step(states[n], inputs[n])
        return states

    def _layered(self, state, inputs: np.ndarray, gathered, k: int) -> tuple[np.ndarray, bool]:
        """The internal inputs (N, nu) with their first world velocity kept in my cell by
        the safety layer, against the neighbours' messages and the obstacles where they
        will be at k + 1 (``gathered``, a ``problem.StepInputs``), and whether it changed
        it (the same ``inputs`` then)."""
        w0 = inputs[0, :2]
        keep_out = gathered.radii + self.config.robot.safety_radius
        obstacles = (gathered.predicted[:, 0], keep_out)
        safe = self.safety.velocity(state[:2], w0, gathered.messages, k, self._sent, obstacles)
        if safe is w0:
            return inputs, False
        inputs = inputs.copy()
        inputs[0, :2] = safe
        return inputs, True

    def _send(self, policy: SharingPolicy, k: int, states: np.ndarray, horizon: int):
        """Pack the plan ``states`` of step ``k`` into the message I share (``horizon``
        predicted steps under ``policy``) and count the step."""
        dt = self.config.mpc.dt
        self._sent = make_message(policy, self.robot_id, k, k * dt, states, horizon)
        self._k = k + 1
        return self._sent

    def _safe_command(self, u: np.ndarray) -> np.ndarray:
        """Clip to the input bounds; a non-finite command becomes braking."""
        if not all_finite(u):
            u = np.zeros(self.nu)
            if self.polar:
                u[1] = self._last_command[1]
        return np.minimum(np.maximum(u, self.u_min), self.u_max)  # np.clip, faster

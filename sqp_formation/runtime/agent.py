"""One robot's real-time loop around a controller (``SQPController``, BVC or reference).

Every period ΔT, on its own clock and at its own phase, the agent takes the latest measured
state and the latest plan of each neighbour, steps the controller and publishes the command
and its plan. Plans are aligned by their time stamps (``align.retime``), plans older than
``max_message_age`` are dropped and a neighbour silent for longer is kept as an inflated
obstacle at its last known position (``align.silent_obstacle``); a plan stamped more than
``FUTURE_STAMP_PERIODS`` periods after my clock is refused. An exception inside the
controller, or a measured state that is not nx finite numbers, is a failed step: the
previous plan, shifted, is flown. A step that overruns its
period is a deadline miss; in ``run`` a timer then publishes the previous plan's next input,
so a period never goes without a command.
"""

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from sqp_formation import sigint
from sqp_formation.errors import ConfigError
from sqp_formation.messages import PlanMessage, make_message
from sqp_formation.model import make_model
from sqp_formation.obstacles import Obstacle
from sqp_formation.runtime.align import coasting_stop, retime, silent_obstacle
from sqp_formation.runtime.guards import LivelockYield, MirrorGuard
from sqp_formation.runtime.wire import CommandMessage, StateMessage, topic

log = logging.getLogger(__name__)

HOLD_AFTER_PERIODS = 1.5  # a neighbour's plan is overdue this many periods after the last

FUTURE_STAMP_PERIODS = 1.0
"""A neighbour's plan stamped more than this many periods after my clock's time as I read
it is refused (not used, not kept; logged when a neighbour's refusals start and when they
end): with agreeing clocks a plan is stamped at its sender's tick, before it is read, so it
is a wrong clock (or a stamp in other units). Kept, it would freeze that neighbour: its
later, correct plans are older than it and never replace it."""

SOLVER_TIME_FRACTION = 0.5
"""Share of the control period an agent's QP solver may take by default
(``real_time_config``)."""


def real_time_config(config, period: float, fraction: float = SOLVER_TIME_FRACTION):
    """``config`` (a ``ControllerConfig``) as an agent runs it in real time: the solver
    (OSQP, or a qpsolvers solver that takes a time limit: ``qpsolvers_backend.LIMIT_OPTIONS``)
    stops after ``fraction`` of the control ``period`` (s) and the step falls back, so a solve
    that would overrun returns in time (``solver.time_limit``). A configuration that sets
    its own ``solver.time_limit`` (> 0) keeps it. Simulations (``simulate``) keep none:
    there a wall-clock limit would make the closed loop depend on the machine's load.

    Parameters
    ----------
    config : the controller configuration
    period : control period (s), > 0
    fraction : of the period, in (0, 1]
    """
    if not (isinstance(fraction, int | float) and 0 < fraction <= 1):
        raise ConfigError("solver_time_fraction", f"must be in (0, 1], got {fraction!r}")
    if config.solver.time_limit > 0:
        return config
    return replace(config, solver=replace(config.solver, time_limit=fraction * period))


@dataclass(frozen=True)
class AgentConfig:
    """Settings of the real-time loop.

    Attributes
    ----------
    period : control period ΔT (s); the controller's sampling time
    phase : offset of my ticks from the clock's origin (s), in [0, period)
    max_message_age : plans older than this are not used (s)
    silent_inflation_cap : most a silent neighbour's obstacle grows beyond r_safety (m)
    plan_hold : once a neighbour's next plan is overdue (none delivered for 1.5 periods),
        its last plan is followed only up to stamp + ``plan_hold`` (s) and held there
        (``align.retime``), as a robot whose agent died stops when the plant's command
        watchdog fires (0.5 s: the world's and the Crazyflie's); 0 or None: no hold
    predict_state : advance the measured state from its stamp to the step's time with the
        command last published (the one the plant was flying meanwhile)
    mirror_guard : release my formation terms while a formed triangle of mine is the
        mirror image of its goals' (``guards.MirrorGuard``; needs the formation's goals)
    livelock_yield : give way (back off along my path) when stalled close to a lower id
        (``guards.LivelockYield``); only for a robot without formation neighbours
    listen : for up to this long after my first state (s), I hold still (zero command,
        a plan holding my position is shared) until every neighbour has been heard, so a
        controller that restarts among moving robots does not plan blind; 0 (the
        default, robots that start together): step at once
    """

    period: float = 0.2
    phase: float = 0.0
    max_message_age: float = 1.0
    silent_inflation_cap: float = 0.4
    plan_hold: float | None = 0.5
    predict_state: bool = True
    mirror_guard: bool = True
    livelock_yield: bool = True
    listen: float = 0.0

    def __post_init__(self):
        for name in ("period", "max_message_age"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(name, f"must be a positive number, got {value!r}")
        if self.plan_hold is not None and not (
            isinstance(self.plan_hold, int | float)
            and math.isfinite(self.plan_hold)
            and self.plan_hold >= 0
        ):
            raise ConfigError("plan_hold", f"must be None or a number >= 0, got {self.plan_hold!r}")
        for name in ("phase", "silent_inflation_cap", "listen"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(name, f"must be a number >= 0, got {value!r}")


@dataclass
class AgentStats:
    """What an agent records (a mutable accumulator; ``to_dict`` for JSON).

    Parameters
    ----------
    steps : controller steps taken
    deadline_misses : steps that ended after their period
    failed_steps : steps whose controller raised, or whose measured state was not nx
        finite numbers
    fallbacks : steps the controller itself answered with its fallback
    plans_sent : plan messages published
    stale_dropped : neighbour plans found older than ``max_message_age`` (per step)
    silent_steps : steps with at least one neighbour kept as a silent obstacle
    step_times : wall time of each controller step (s)
    solver_times : the solver's share of each successful step (s)
    message_ages : age of every fresh neighbour plan used, at use (s)
    failures : what each failed step raised (the first 20 are kept by ``to_dict``)
    give_ways : times I gave way in a detected livelock (``guards.LivelockYield``)
    formation_releases : times my formation terms were released, a formed triangle
        mirrored (``guards.MirrorGuard``)
    listening_steps : ticks I held still at the start, a neighbour not yet heard
        (``AgentConfig.listen``)
    overdue_steps : neighbour plans used while overdue, with the neighbour's coasting
        stop added as an obstacle (``align.coasting_stop``)
    """

    steps: int = 0
    deadline_misses: int = 0
    failed_steps: int = 0
    fallbacks: int = 0
    plans_sent: int = 0
    stale_dropped: int = 0
    silent_steps: int = 0
    step_times: list[float] = field(default_factory=list)
    solver_times: list[float] = field(default_factory=list)
    message_ages: list[float] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    give_ways: int = 0
    formation_releases: int = 0
    listening_steps: int = 0
    overdue_steps: int = 0

    def to_dict(self) -> dict:
        """The statistics as a JSON-ready dict (the field names as keys)."""
        return {
            "steps": self.steps,
            "deadline_misses": self.deadline_misses,
            "failed_steps": self.failed_steps,
            "fallbacks": self.fallbacks,
            "plans_sent": self.plans_sent,
            "stale_dropped": self.stale_dropped,
            "silent_steps": self.silent_steps,
            "step_times": list(self.step_times),
            "solver_times": list(self.solver_times),
            "message_ages": list(self.message_ages),
            "failures": self.failures[:20],
            "give_ways": self.give_ways,
            "formation_releases": self.formation_releases,
            "listening_steps": self.listening_steps,
            "overdue_steps": self.overdue_steps,
        }


@dataclass(frozen=True)
class Neighbour:
    """The newest plan heard from one neighbour.

    Parameters
    ----------
    message : its plan
    stamp : the plan's time stamp, its sender's clock (s)
    delivered : when it was delivered, my clock (s)
    """

    message: PlanMessage
    stamp: float
    delivered: float = -math.inf


class Agent:
    """The real-time loop of robot ``robot`` in swarm ``swarm``.

    Parameters
    ----------
    controller : object with ``step(state, obstacles, messages, k) -> StepResult`` and a
        ``config`` (``ControllerConfig``)
    transport : a ``Transport`` (in-process or Zenoh); its clock is the agent's clock
    robot : my robot id
    swarm : swarm name of the key expressions
    neighbours : ids of the robots whose plans I listen to
    config : ``AgentConfig``
    obstacles : ``f(t) -> list[Obstacle]``, the known obstacles at my clock's time t (s);
        none by default
    goals : robot id -> goal state of every robot of my formation (for
        ``AgentConfig.mirror_guard``); None: no mirror guard
    """

    def __init__(
        self,
        controller,
        transport,
        robot: int,
        swarm: str,
        neighbours: Sequence[int],
        config: AgentConfig | None = None,
        obstacles: Callable[[float], list[Obstacle]] | None = None,
        goals: Mapping[int, Sequence[float]] | None = None,
    ):
        self.controller = controller
        self.transport = transport
        self.robot = int(robot)
        self.swarm = swarm
        self.config = config or AgentConfig(period=controller.config.mpc.dt)
        self.neighbours = [int(j) for j in neighbours if int(j) != self.robot]
        self.obstacles = obstacles or (lambda t: [])
        c = controller.config
        self._dt = c.mpc.dt
        self._horizon = c.mpc.horizon
        self._interpolate = c.avoidance.interpolate
        self._policy = c.avoidance.policy
        self._safety = c.robot.safety_radius
        # a neighbour kept as an obstacle: my obstacle keep-out is r_safety, so a radius of
        # 2 robot_keep_out - r_safety keeps the robots' distance 2 robot_keep_out (the
        # avoidance.safety_margin included; r_safety exactly when the margin is 0)
        self._neighbour_radius = 2 * c.robot_keep_out - c.robot.safety_radius
        self._v_max = c.mpc.v_max
        self._nu = int(getattr(controller, "nu", 3))
        self._model = make_model(c)
        self._nx = int(getattr(controller, "nx", self._model.nx))
        self._state_key = topic(swarm, "state", robot)
        self._cmd_key = topic(swarm, "cmd", robot)
        self._plan_key = topic(swarm, "plan", robot)
        self._plan_keys = {j: topic(swarm, "plan", j) for j in self.neighbours}
        transport.subscribe(self._state_key)
        for key in self._plan_keys.values():
            transport.subscribe(key)
        self.heard: dict[int, Neighbour] = {}
        self._refusing: dict[int, int] = {}  # neighbour -> my steps its plan was refused at
        self.stats = AgentStats()
        self._last_plan: tuple[int, np.ndarray, np.ndarray] | None = None  # k, states, inputs
        self._origin: float | None = None  # time of my step 0 (s)
        self._lock = threading.Lock()
        self.last_state: np.ndarray | None = None
        self._last_command: np.ndarray | None = None
        # the trap rules need a controller with a goal and formation neighbours to change
        goal = getattr(controller, "goal", None)
        self._goal = None if goal is None else np.array(goal, dtype=float)
        self._formation = dict(getattr(controller, "formation", None) or {})
        self.mirror = (
            MirrorGuard(self.robot, goals, self._formation)
            if self.config.mirror_guard
            and goals is not None
            and len(self._formation) >= 2
            and hasattr(controller, "set_formation")
            else None
        )
        self.livelock = (
            LivelockYield(
                self.robot,
                self._goal,
                self.config.period,
                near=2 * self._safety + 0.6,
            )
            if self.config.livelock_yield
            and self._goal is not None
            and not self._formation  # a formation travels together; its members stay close
            and hasattr(controller, "set_goal")
            else None
        )

    # -- one step ----------------------------------------------------------------------
    def tick_index(self, now: float) -> int:
        """My control step k at time ``now`` (s): whole periods since my first tick."""
        if self._origin is None:
            return 0
        return round((now - self._origin) / self.config.period)

    def tick_time(self, k: int) -> float:
        """Time (s) of my step ``k``."""
        return (self._origin or 0.0) + k * self.config.period

    def gather(self, now: float, k: int) -> tuple[list[PlanMessage], list[Obstacle]]:
        """Fresh neighbour plans (retimed to my step ``k`` at ``now``), and as obstacles
        the silent neighbours and the coasting stops of those whose plan is overdue. A plan
        stamped more than ``FUTURE_STAMP_PERIODS`` periods after my clock as it is read
        (``transport.now()``: later than ``now``, the step's scheduled time, in a step that
        started late) is refused."""
        ahead = FUTURE_STAMP_PERIODS * self.config.period
        for j, key in self._plan_keys.items():
            got = self.transport.latest(key)
            if got is None:
                continue
            try:
                message = PlanMessage.from_bytes(got[0])
            except ValueError as err:
                log.warning("robot %d: bad plan on %s: %s", self.robot, key, err)
                continue
            clock = self.transport.now()
            if message.time > clock + ahead:
                self._refuse(j, key, message.time, clock, ahead)
                continue
            self._refusals_end(j)
            old = self.heard.get(j)
            if old is None or message.time > old.stamp:
                self.heard[j] = Neighbour(message, message.time, got[1])
        fresh, silent = [], []
        limit = self.config.max_message_age
        hold = self.config.plan_hold or None
        # a neighbour whose next plan is overdue may have died: it then stops where its
        # plan puts it at stamp + hold (its plant's watchdog); a late but regular stream of
        # plans (a delay) is followed as it is
        overdue = HOLD_AFTER_PERIODS * self.config.period
        for j in self.neighbours:
            n = self.heard.get(j)
            if n is None:
                continue
            age = now - n.stamp
            if age <= limit:
                held = hold if hold is not None and now - n.delivered > overdue else None
                try:
                    aligned = retime(
                        n.message, now, k, self._dt, self._horizon, self._interpolate, held, True
                    )
                except (ValueError, FloatingPointError) as err:  # a plan I cannot use
                    log.warning("robot %d: plan of robot %d not retimed: %s", self.robot, j, err)
                    aligned = None
                if aligned is not None:
                    fresh.append(aligned)
                    self.stats.message_ages.append(age)
                    if held is not None:  # it may be dead: not a partner that gives way
                        stop = coasting_stop(n.message, self._neighbour_radius, held, self._dt)
                        if stop is not None:
                            silent.append(stop)
                            self.stats.overdue_steps += 1
                    continue
            self.stats.stale_dropped += 1
            silent.append(
                silent_obstacle(
                    n.message,
                    age,
                    self._neighbour_radius,
                    self._v_max,
                    self.config.silent_inflation_cap,
                    hold or 0.0,
                    self._dt,
                )
            )
        return fresh, silent

    def _refuse(self, j: int, key: str, stamp: float, clock: float, ahead: float) -> None:
        """Count neighbour ``j``'s plan (on ``key``, stamped ``stamp``) refused at my
        clock's ``clock`` (s); the first refusal of a run of them is logged."""
        if j not in self._refusing:
            log.warning(
                "robot %d: plan on %s stamped %.6g s, more than %g s after my clock's %.6g s:"
                " refused, and its next ones until one is not",
                self.robot,
                key,
                stamp,
                ahead,
                clock,
            )
        self._refusing[j] = self._refusing.get(j, 0) + 1

    def _refusals_end(self, j: int) -> None:
        """Neighbour ``j``'s plan is not from the future: log the end of its refusals."""
        refused = self._refusing.pop(j, 0)
        if refused:
            log.warning(
                "robot %d: plans of robot %d accepted again after %d of my steps refused them",
                self.robot,
                j,
                refused,
            )

    def step_once(self, now: float | None = None) -> np.ndarray | None:
        """Read, step, publish at time ``now`` (s; the transport's clock by default).

        Returns the command published (nu,), or None when no state has arrived yet.
        """
        now = self.transport.now() if now is None else now
        got = self.transport.latest(self._state_key)
        if got is None:
            return None
        try:
            measured = StateMessage.from_bytes(got[0])
        except ValueError as err:
            log.warning("robot %d: bad state: %s", self.robot, err)
            return None
        state = measured.state
        unusable = self._unusable(state)
        if self._origin is None:
            self._origin = now
        if unusable is not None:
            return self._failed_measurement(self.tick_index(now), now, unusable)
        lag = now - measured.stamp
        last = self._last_command
        if self.config.predict_state and last is not None and 0 < lag < self.config.period:
            state = replace(self._model, dt=lag).step(state, last)
        self.last_state = state
        k = self.tick_index(now)
        stale = self.stats.stale_dropped
        messages, silent = self.gather(now, k)
        if self._listening(now):
            return self._hold(k, now, state)
        self._guard(now, state)
        if self.stats.stale_dropped > stale:
            self.stats.silent_steps += 1
        obstacles = [*self.obstacles(now), *silent]
        t0 = time.perf_counter()
        try:
            result = self.controller.step(state, obstacles, messages, k)
            command = np.asarray(result.command, dtype=float)
            if not np.all(np.isfinite(command)):
                raise FloatingPointError("non-finite command")
            states = np.asarray(result.plan_states, dtype=float)
            inputs = np.asarray(result.plan_inputs, dtype=float)
            if not (np.all(np.isfinite(states)) and np.all(np.isfinite(inputs))):
                raise FloatingPointError("non-finite plan")
            if result.fallback is not None:
                self.stats.fallbacks += 1
            message = result.message
            self.stats.solver_times.append(float(result.solver_time))
        except Exception as err:  # a failed step, not a dead agent
            self._failed(k, f"{type(err).__name__}: {err}")
            command, states, inputs = self._shifted(k, state)
            message = None
        return self._finish(k, now, t0, command, (states, inputs), message)

    def _failed(self, k: int, problem: str) -> None:
        """Count and log a failed step at ``k``."""
        self.stats.failed_steps += 1
        self.stats.failures.append(f"step {k}: {problem}")
        log.warning("robot %d step %d failed: %s", self.robot, k, problem)

    def _finish(
        self,
        k: int,
        now: float,
        t0: float,
        command: np.ndarray,
        plan: tuple[np.ndarray, np.ndarray] | None,
        message: PlanMessage | None,
    ) -> np.ndarray:
        """End step ``k`` begun at ``t0`` (``perf_counter``): count it, keep ``plan``
        (states (N+1, nx), inputs (N, nu)), publish ``command`` and the plan's message
        (``message``, or one made from the plan's states); ``plan`` None: no plan, none
        shared."""
        self.stats.step_times.append(time.perf_counter() - t0)
        self.stats.steps += 1
        if plan is not None:
            with self._lock:
                self._last_plan = (k, *plan)
            if message is None:
                message = make_message(self._policy, self.robot, k, now, plan[0], self._horizon)
            stamped = PlanMessage(self.robot, k, now, message.indices, message.states)
        self._publish_command(command, now)
        if plan is not None:
            self.transport.publish(self._plan_key, stamped.to_bytes())
            self.stats.plans_sent += 1
        return command

    def _unusable(self, state: np.ndarray) -> str | None:
        """What is wrong with a measured ``state``, or None when it is nx finite numbers."""
        if state.shape != (self._nx,):
            return f"measured state: expected {self._nx} numbers, got {state.size}"
        if not np.all(np.isfinite(state)):
            return f"measured state: expected finite numbers, got {state.tolist()}"
        return None

    def _failed_measurement(self, k: int, now: float, problem: str) -> np.ndarray:
        """A failed step at ``k`` for an unusable measured state (``problem``): the
        controller is not stepped, the last plan shifted is flown and shared (its start not
        replaced by the measurement); with no plan, a plan holding the last usable state;
        with neither, a zero command and no plan (my position is not known)."""
        t0 = time.perf_counter()
        self._failed(k, problem)
        with self._lock:
            known = self._last_plan is not None or self.last_state is not None
        if not known:
            return self._finish(k, now, t0, np.zeros(self._nu), None, None)
        command, states, inputs = self._shifted(k, None)
        return self._finish(k, now, t0, command, (states, inputs), None)

    def _listening(self, now: float) -> bool:
        """Whether I still hold still at the start: a neighbour not yet heard, within
        ``AgentConfig.listen`` of my first state."""
        return now - self._origin < self.config.listen and any(
            j not in self.heard for j in self.neighbours
        )

    def _hold(self, k: int, now: float, state: np.ndarray) -> np.ndarray:
        """Listen instead of stepping at ``k``: before my first step (the only time I
        listen) ``_shifted`` gives a zero command and a plan holding my position at
        ``state``; it is shared, so the others see where I am."""
        self.stats.listening_steps += 1
        command, states, _ = self._shifted(k, state)
        message = make_message(self._policy, self.robot, k, now, states, self._horizon)
        self._publish_command(command, now)
        self.transport.publish(self._plan_key, message.to_bytes())
        self.stats.plans_sent += 1
        return command

    def _guard(self, now: float, state: np.ndarray) -> None:
        """The trap rules (``guards``): release or restore my formation terms, give way or
        take my goal back, from my state and the neighbours' latest plans."""
        if self.mirror is None and self.livelock is None:
            return
        limit = self.config.max_message_age
        positions = {
            j: np.asarray(n.message.states[0, :2], dtype=float)
            for j, n in self.heard.items()
            if now - n.stamp <= limit
        }
        me = np.asarray(state, dtype=float)[:2]
        if self.mirror is not None:
            was = self.mirror.released
            if self.mirror.update(me, positions) != was:
                self.controller.set_formation({} if self.mirror.released else self._formation)
                self.stats.formation_releases += int(self.mirror.released)
                log.info(
                    "robot %d: formation %s", self.robot, "released" if not was else "restored"
                )
        if self.livelock is not None:
            was = self.livelock.target
            target = self.livelock.update(now, me, positions)
            if target is not was:
                goal = self._goal.copy()
                if target is not None:
                    goal[:2] = target
                    self.stats.give_ways += 1
                self.controller.set_goal(goal)
                log.info(
                    "robot %d: %s", self.robot, "gives way" if target is not None else "goes on"
                )

    def _shifted(
        self, k: int, state: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The last plan shifted to step ``k``, started at ``state`` (its own start when
        None): command, states (N+1, nx), inputs (N, nu); braking (zeros) once it is used
        up or when there is none (holding ``state``, or the last usable state)."""
        N = self._horizon
        with self._lock:
            last = self._last_plan
        if last is None:
            held = self.last_state if state is None else state
            states = np.repeat(np.asarray(held, dtype=float)[None], N + 1, axis=0)
            return np.zeros(self._nu), states, np.zeros((N, self._nu))
        k0, states0, inputs0 = last
        s = max(k - k0, 0)
        inputs = np.zeros_like(inputs0)
        if s < N:
            inputs[: N - s] = inputs0[s:]
        idx = np.minimum(np.arange(N + 1) + s, N)
        states = states0[idx].copy()
        if state is not None:
            states[0, : len(state)] = state
        command = inputs[0].copy()
        return command, states, inputs

    def _publish_command(self, command: np.ndarray, now: float) -> None:
        command = np.asarray(command, dtype=float)
        self._last_command = command
        msg = CommandMessage(self.robot, now, command)
        self.transport.publish(self._cmd_key, msg.to_bytes())

    def publish_stop(self) -> None:
        """Publish a zero command (the robot stops)."""
        self._publish_command(np.zeros(self._nu), self.transport.now())

    # -- the real-time loop ------------------------------------------------------------
    def run(self, until: float, stop: threading.Event | None = None) -> AgentStats:
        """Step every period at my phase on the transport's clock until ``until`` (s) or
        ``stop`` is set; sleeps in between. A zero command is published on the way out."""
        stop = stop or threading.Event()
        period = self.config.period
        now = self.transport.now()
        # my ticks: phase + j * period on the clock, starting at the next one
        next_tick = self.config.phase + period * math.ceil((now - self.config.phase) / period)
        try:
            while not stop.is_set():
                now = self.transport.now()
                if now >= until:
                    break
                if now < next_tick:
                    stop.wait(min(next_tick - now, 0.05))
                    continue
                k_before = self.tick_index(next_tick)
                timer = threading.Timer(
                    max(next_tick + period - self.transport.now(), 0.0),
                    self._deadline_fallback,
                    args=(k_before + 1,),
                )
                timer.daemon = True
                try:
                    # deaf: a Ctrl-C is the main thread's (sigint); within the try, so that
                    # a press raised as it starts still cancels it
                    sigint.start_deaf(timer)
                    self.step_once(next_tick)
                finally:
                    timer.cancel()
                    if timer.ident is not None:  # started: a cancelled timer ends at once
                        timer.join()  # none outlives me
                done = self.transport.now()
                if done > next_tick + period:
                    self.stats.deadline_misses += 1
                # the next tick still ahead of us (a miss skips the periods it overran)
                next_tick += period * max(1, math.floor((done - next_tick) / period) + 1)
        finally:
            try:
                self.publish_stop()
            except Exception as err:  # the transport may be gone already
                log.warning("robot %d: could not publish the stop: %s", self.robot, err)
        return self.stats

    def _deadline_fallback(self, k: int) -> None:
        """The step is still running at the end of its period: fly the last plan shifted."""
        state = self.last_state if self.last_state is not None else np.zeros(3)
        command, _, _ = self._shifted(k, state)
        self._publish_command(command, self.transport.now())

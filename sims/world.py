"""The plant of the real-time runtime, and the asynchronous run on a virtual clock.

``World`` integrates the true model (eq. 4.5) at ``rate`` Hz (50 by default) on its
transport's clock, with the configured process noise; it publishes each robot's measured
state on ``sqp/<swarm>/state/<i>``, applies each robot's latest command from
``sqp/<swarm>/cmd/<i>``, and stops a robot whose commands stopped arriving 0.5 s ago (as
the Crazyflie firmware levels out after 500 ms). ``World.metrics`` computes the keys of
``sqp-formation run`` from the true states (``sims.metrics``).

``run_virtual`` drives a ``World`` and one ``Agent`` per robot over an
``InProcessNetwork`` on a virtual clock: the same asynchronous code path as the processes
over Zenoh (random phases, time-stamped plans, stale drop, silent neighbours, seeded
faults), faster than real time and reproducible from the seed. ``world_process`` is the
plant as its own process over Zenoh (``sqp-formation world``; ``docs/runtime.md``).
"""

import heapq
import json
import logging
import math
import time
from dataclasses import replace

import numpy as np

from sims.formation_spec import plan_formation
from sims.metrics import run_metrics, summary_stats
from sims.noise import ProcessNoise
from sims.run_log import FormationPhase, RunLog
from sims.scenario import Scenario
from sims.simulator import _all_reached, _apply_formation, _run_complete, obstacles_at
from sqp_formation.config import ControllerConfig
from sqp_formation.errors import ConfigError
from sqp_formation.messages import HEADER_SIZE
from sqp_formation.model import make_model
from sqp_formation.obstacles import obstacle_arrays
from sqp_formation.runtime.agent import Agent, AgentConfig, real_time_config
from sqp_formation.runtime.faults import FaultConfig
from sqp_formation.runtime.transport import InProcessNetwork
from sqp_formation.runtime.wire import CommandMessage, StateMessage, topic

log = logging.getLogger(__name__)

WATCHDOG_S = 0.5  # a robot without a new command for this long is stopped (s)
ASYNC_MARGIN_M = 0.02  # added to every agent's safety distance (docs/runtime.md)
WORLD_RATE_HZ = 50.0


class _Slot:
    """Records what ``sims.simulator._apply_formation`` gives one robot."""

    def __init__(self):
        self.goal = None
        self.neighbours: dict[int, float] = {}

    def set_goal(self, goal) -> None:
        self.goal = np.asarray(goal, dtype=float)

    def set_formation(self, neighbours) -> None:
        self.neighbours = dict(neighbours)


def check_runtime_scenario(scenario: Scenario) -> None:
    """Refuse what the runtime does not carry out: formation events (reshape, remove).

    Parameters
    ----------
    scenario : the scenario to run
    """
    if scenario.events:
        raise ConfigError(
            "scenario",
            f"{scenario.name!r} has formation events; the runtime "
            "does not run events (use sqp-formation run)",
        )


def formation_setup(scenario: Scenario) -> tuple[np.ndarray, list[dict], tuple]:
    """Every robot's goal and formation neighbours at the start, as ``simulate`` sets them.

    Parameters
    ----------
    scenario : the scenario

    Returns
    -------
    goals : (M, nx) goal states
    neighbours : per robot, formation neighbour id -> desired distance (m)
    phases : the formation phases (``FormationPhase``), empty without a formation
    """
    goals = np.array([r.goal for r in scenario.robots], dtype=float)
    slots = [_Slot() for _ in scenario.robots]
    phases: tuple = ()
    if scenario.formation is not None:
        starts = np.array([r.start for r in scenario.robots], dtype=float)
        plan = plan_formation(scenario.formation, starts[:, :2], np.arange(len(starts)))
        goals = _apply_formation(plan, slots, goals, scenario)
        phases = (FormationPhase(0.0, plan.edges, plan.lengths),)
    return goals, [s.neighbours for s in slots], phases


def with_margin(scenario: Scenario, margin: float) -> Scenario:
    """``scenario`` with ``margin`` (m) added to the robots' safety distance.

    Parameters
    ----------
    scenario : the scenario
    margin : extra safety distance (m), >= 0
    """
    if not (isinstance(margin, int | float) and math.isfinite(margin) and margin >= 0):
        raise ConfigError("async-margin", f"must be a number >= 0 (m), got {margin!r}")
    if margin == 0:
        return scenario
    c = scenario.controller
    robot = replace(c.robot, safety_distance=c.robot.safety_distance + margin)
    return replace(scenario, controller=replace(c, robot=robot))


def with_silent_slots(scenario: Scenario) -> Scenario:
    """``scenario`` with obstacle slots for the neighbours that fall silent.

    In the runtime a neighbour not heard from (or whose agent died) is kept as an
    obstacle (``runtime.align.silent_obstacle``, ``coasting_stop``), so the obstacle slots
    that ``sims.scenario.fitted_slots`` sized to the scenario's obstacles are raised to
    what the default configuration has for them and the other robots together:
    min(``ControllerConfig().max_obstacles``, obstacles + robots - 1), never lowered.

    Parameters
    ----------
    scenario : the scenario
    """
    c = scenario.controller
    wanted = min(
        ControllerConfig().max_obstacles, len(scenario.obstacles) + len(scenario.robots) - 1
    )
    if c.max_obstacles >= wanted:
        return scenario
    return replace(scenario, controller=replace(c, max_obstacles=wanted))


def runtime_config(scenario: Scenario, margin: float = 0.0):
    """The ``ControllerConfig`` a robot of ``scenario`` runs in real time (the agents,
    ``fly``): ``margin`` (m) more safety distance (``with_margin``), obstacle slots for
    silent neighbours (``with_silent_slots``), and a solver that stops at half the period
    (``runtime.agent.real_time_config``).

    Parameters
    ----------
    scenario : the scenario
    margin : extra safety distance (m), >= 0
    """
    config = with_silent_slots(with_margin(scenario, margin)).controller
    return real_time_config(config, config.mpc.dt)


def make_controller(scenario: Scenario, robot: int, factory=None, margin: float = 0.0):
    """Robot ``robot``'s controller with its goal and formation neighbours, configured
    for real time (``runtime_config``).

    Parameters
    ----------
    scenario : the scenario
    robot : robot id
    factory : ``f(config, goal, robot_id)``; ``SQPController`` by default
    margin : added to the safety distance the controller keeps (m; ``with_margin``)
    """
    if factory is None:
        from sqp_formation.controller import SQPController

        factory = SQPController
    goals, neighbours, _ = formation_setup(scenario)
    controller = factory(runtime_config(scenario, margin), goals[robot], robot)
    if neighbours[robot]:
        controller.set_formation(neighbours[robot])
    return controller


class InjectedFailures:
    """A controller whose every ``every``-th step raises, as a solver that throws would.

    Parameters
    ----------
    inner : the controller wrapped (its ``config``, ``nu``, ``set_goal``, ``set_formation``
        and ``formation`` are passed through)
    every : raise on steps every, 2 every, ...; 0 never
    """

    def __init__(self, inner, every: int):
        self.inner = inner
        self.every = int(every)
        self.calls = 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def step(self, state, obstacles, messages, k):
        """The inner controller's step, or a ``RuntimeError`` on every ``every``-th call.

        Parameters
        ----------
        state : measured state (nx,)
        obstacles : obstacles now
        messages : neighbours' plans
        k : my control step
        """
        self.calls += 1
        if self.every and self.calls % self.every == 0:
            raise RuntimeError(f"injected failure (step call {self.calls})")
        return self.inner.step(state, obstacles, messages, k)


def make_agent(
    scenario: Scenario,
    robot: int,
    transport,
    swarm: str,
    phase: float,
    t0: float,
    max_message_age: float | None = None,
    factory=None,
    margin: float = ASYNC_MARGIN_M,
    fail_every: int = 0,
    restarted: bool = False,
) -> Agent:
    """An ``Agent`` for robot ``robot`` of ``scenario`` on ``transport``.

    Parameters
    ----------
    scenario : the scenario
    robot : robot id
    transport : a ``Transport``
    swarm : swarm name of the key expressions
    phase : the agent's phase offset (s), in [0, dt)
    t0 : the run's start on the transport's clock (s): obstacles move from there
    max_message_age : plans older than this are dropped (s); 1 s by default
    factory : controller class, ``SQPController`` by default
    margin : added to the controller's safety distance (m): unsynchronised neighbours
        plan from each other's plans up to a period old, and their buffered constraints
        then overlap by up to about 2 cm (``docs/runtime.md``)
    fail_every : make every ``fail_every``-th controller step raise (``InjectedFailures``)
    restarted : the agent takes over a robot among running ones: it listens first, for up
        to ``max_message_age`` (``AgentConfig.listen``)
    """
    dt = scenario.controller.mpc.dt
    config = AgentConfig(period=dt, phase=phase % dt)
    if max_message_age is not None:
        config = replace(config, max_message_age=max_message_age)
    if restarted:
        config = replace(config, listen=config.max_message_age)
    obstacles = scenario.obstacles
    controller = make_controller(scenario, robot, factory, margin)
    if fail_every:
        controller = InjectedFailures(controller, fail_every)
    return Agent(
        controller,
        transport,
        robot,
        swarm,
        [j for j in range(len(scenario.robots)) if j != robot],
        config,
        obstacles=lambda t: obstacles_at(obstacles, t - t0),
        goals=dict(enumerate(formation_setup(scenario)[0])) if scenario.formation else None,
    )


class World:
    """The simulated plant on a transport's clock.

    Parameters
    ----------
    scenario : the scenario (robots' starts and goals, obstacles, duration, tolerance)
    transport : a ``Transport``; the world publishes states and reads commands on it
    swarm : swarm name of the key expressions
    rate : integration and publishing rate (Hz), >= 1
    noise : process noise (``sims.noise.ProcessNoise``), drawn once per control period
    watchdog : a robot whose latest command arrived longer ago than this is stopped (s)
    hold_until : with robots stopped by the watchdog, keep running until this time after
        the start (s) before ending because every other robot has reached
    """

    def __init__(
        self,
        scenario: Scenario,
        transport,
        swarm: str = "swarm",
        rate: float = WORLD_RATE_HZ,
        noise: ProcessNoise | None = None,
        watchdog: float = WATCHDOG_S,
        hold_until: float = 0.0,
    ):
        if not (isinstance(rate, int | float) and math.isfinite(rate) and rate >= 1):
            raise ConfigError("world_rate", f"must be a number >= 1 (Hz), got {rate!r}")
        self.scenario = scenario
        self.transport = transport
        self.swarm = swarm
        cfg = scenario.controller
        model = make_model(cfg)
        self.h = 1.0 / rate
        self.dt = cfg.mpc.dt
        self._model = replace(model, dt=self.h)
        self.M = len(scenario.robots)
        self.nx, self.nu = model.nx, model.nu
        self.noise = noise or ProcessNoise(0, 0)
        self.watchdog = watchdog
        self.hold_until = hold_until
        self.goals, _, self.phases = formation_setup(scenario)
        self.state = np.array([r.start for r in scenario.robots], dtype=float)
        self._cmd_keys = [topic(swarm, "cmd", i) for i in range(self.M)]
        self._state_keys = [topic(swarm, "state", i) for i in range(self.M)]
        for key in self._cmd_keys:
            transport.subscribe(key)
        self.t0: float | None = None
        self.t = 0.0
        self._n = 0  # substeps taken
        self._noise_period = -1
        self._noise_velocity = np.zeros((self.M, self.nx))
        self._times: list[float] = []
        self._states: list[np.ndarray] = []
        self._commands: list[np.ndarray] = []
        self.stopped = np.ones(self.M, dtype=bool)  # no command yet
        self.watchdog_stops = 0
        self.reached_at: float | None = None
        self.max_lag = 0.0

    def start(self, t0: float) -> None:
        """Begin at time ``t0`` on the transport's clock and publish the initial states.

        Parameters
        ----------
        t0 : the start time (s)
        """
        self.t0 = self.t = float(t0)
        self._times.append(0.0)
        self._states.append(self.state.copy())
        self._check_reached()
        self.publish()

    def publish(self) -> None:
        """Publish every robot's measured state, stamped with the world's time."""
        for i, key in enumerate(self._state_keys):
            msg = StateMessage(i, self.t, self.state[i])
            self.transport.publish(key, msg.to_bytes())

    def _commands_now(self) -> np.ndarray:
        u = np.zeros((self.M, self.nu))
        for i, key in enumerate(self._cmd_keys):
            got = self.transport.latest(key)
            fresh = got is not None and self.t - got[1] <= self.watchdog
            if fresh:
                try:
                    cmd = CommandMessage.from_bytes(got[0]).command
                except ValueError as err:
                    log.warning("world: bad command on %s: %s", key, err)
                    fresh = False
                else:
                    if cmd.shape == (self.nu,) and np.all(np.isfinite(cmd)):
                        u[i] = cmd
                    else:
                        fresh = False
            if not fresh and not self.stopped[i] and got is not None:
                self.watchdog_stops += 1
            self.stopped[i] = not fresh
        return u

    def advance(self, now: float) -> None:
        """Integrate every whole substep up to ``now`` (s), then publish the states.

        Parameters
        ----------
        now : the transport's time (s)
        """
        if self.t0 is None:
            raise RuntimeError("World.advance before World.start")
        stepped = False
        while self.t0 + (self._n + 1) * self.h <= now + 1e-9:
            u = self._commands_now()
            period = int((self.t - self.t0) / self.dt + 1e-9)
            if period != self._noise_period:
                self._noise_period = period
                self._noise_velocity = self.noise.displacement(self.dt, self.M, self.nx) / self.dt
            self.state = self._model.step(self.state, u) + self.h * self._noise_velocity
            self._n += 1
            self.t = self.t0 + self._n * self.h
            self._times.append(self._n * self.h)
            self._states.append(self.state.copy())
            self._commands.append(u)
            self._check_reached()
            stepped = True
        self.max_lag = max(self.max_lag, now - self.t)
        if stepped:
            self.publish()

    def next_due(self) -> float:
        """Clock time (s) of the next substep."""
        return self.t0 + (self._n + 1) * self.h

    def _check_reached(self) -> None:
        if self.reached_at is None and self._reached(np.ones(self.M, dtype=bool)):
            self.reached_at = self.t - self.t0

    def _reached(self, which) -> bool:
        tol = self.scenario.goal_tolerance
        return _run_complete(self.state, self.goals, which, tol, self.phases)

    def robots_reached(self) -> list[bool]:
        """Per robot, whether it is within the goal tolerance now."""
        err = np.linalg.norm(self.state[:, :2] - self.goals[:, :2], axis=1)
        return [bool(e < self.scenario.goal_tolerance) for e in err]

    def done(self) -> bool:
        """All robots reached, the scenario's duration is over, or every robot still
        commanded has reached after ``hold_until`` (the others were stopped by the
        watchdog)."""
        if self.t0 is None:
            return False
        elapsed = self.t - self.t0
        if self.reached_at is not None or elapsed >= self.scenario.duration - 1e-9:
            return True
        alive = ~self.stopped
        return bool(
            elapsed >= self.hold_until
            and alive.any()
            and (~alive).any()
            and elapsed > 1.0
            and _all_reached(self.state, self.goals, alive, self.scenario.goal_tolerance)
        )

    def log(self) -> RunLog:
        """The run so far as a ``RunLog`` sampled at the world's rate (dt = 1 / rate)."""
        times = np.array(self._times)
        states = np.array(self._states)
        T = len(self._commands)
        commands = np.array(self._commands).reshape(T, self.M, self.nu)
        centres0, velocities, radii = obstacle_arrays(self.scenario.obstacles)
        centres = centres0[None] + velocities[None] * times[:, None, None]
        reached_step = None
        if self.reached_at is not None:
            reached_step = round(self.reached_at / self.h)
        cfg = self.scenario.controller
        indices = cfg.avoidance.policy.indices(cfg.mpc.horizon)
        return RunLog(
            name=self.scenario.name,
            dt=self.h,
            times=times,
            states=states,
            commands=commands,
            plans=np.zeros((T, self.M, 1, self.nx)),
            goals=self.goals,
            obstacle_centres=centres,
            obstacle_radii=radii,
            robot_radius=cfg.robot.radius,
            safety_radius=cfg.robot.safety_radius,
            step_time=np.zeros(0),
            solver_time=np.zeros(0),
            fallbacks=np.zeros((T, self.M), dtype=bool),
            statuses=np.full((T, self.M), "", dtype=object),
            reached_step=reached_step,
            map_bounds=cfg.mpc.map_bounds,
            shared_indices=indices,
            shared_packages=indices.size,
            message_bytes=HEADER_SIZE + indices.size * (2 + 8 * self.nx),
            noise_level=self.noise.level,
            seed=self.noise.seed,
            solver=cfg.solver.backend,
            formation=self.phases,
        )

    def save_trace(self, path) -> None:
        """Write the recorded run to ``path`` (``.npz``: times, states, commands, goals).

        Parameters
        ----------
        path : file to write
        """
        log = self.log()
        with open(path, "wb") as f:  # a file object: numpy adds no ".npz" to the name given
            np.savez_compressed(
                f, times=log.times, states=log.states, commands=log.commands, goals=log.goals
            )

    def metrics(self) -> dict:
        """The keys of ``sqp-formation run`` from the true states, plus the world's own.

        ``energy`` is the sum of u' R u per control period (the recorded commands at the
        world's rate, times h / dt), as ``run`` sums it; ``safety_intrusions`` counts
        robot-samples at the world's rate. Added: ``robots_reached`` (per robot, within the
        tolerance at the end), ``watchdog_stops``, ``world_rate_hz`` and
        ``world_max_lag_ms`` (how far the integration fell behind the clock).
        """
        m = run_metrics(self.log(), self.scenario.controller.mpc.input_weight)
        m["energy"] *= self.h / self.dt
        m["robots_reached"] = self.robots_reached()
        m["watchdog_stops"] = int(self.watchdog_stops)
        m["world_rate_hz"] = 1.0 / self.h
        m["world_max_lag_ms"] = 1e3 * self.max_lag
        return m


def _ms(values) -> dict:
    s = summary_stats(np.asarray(values, dtype=float))
    return {k: s[k] for k in ("median", "p95", "p99", "max")}


def aggregate(world: dict, agents: list[dict], wall_time: float) -> dict:
    """The world's metrics with the agents' statistics merged in (the ``launch`` keys).

    Parameters
    ----------
    world : ``World.metrics()``
    agents : ``AgentStats.to_dict()`` of every agent run, with ``plans_arrived`` and
        ``plans_delivered`` (plan messages that reached its endpoint and those that got
        through the injected faults)
    wall_time : wall-clock duration of the run (s)
    """
    out = dict(world)
    steps = [t for a in agents for t in a["step_times"]]
    solver = [t for a in agents for t in a.get("solver_times", [])]
    ages = [t for a in agents for t in a["message_ages"]]
    out["step_time_ms"] = summary_stats(np.asarray(steps))
    out["solver_time_ms"] = summary_stats(np.asarray(solver))
    out["fallbacks"] = int(sum(a["fallbacks"] + a["failed_steps"] for a in agents))
    out["failed_steps"] = int(sum(a["failed_steps"] for a in agents))
    out["deadline_misses"] = int(sum(a["deadline_misses"] for a in agents))
    out["message_age_ms"] = _ms(ages)
    out["agent_step_time_ms"] = _ms(steps)
    out["messages_sent"] = int(sum(a["plans_sent"] for a in agents))
    arrived = int(sum(a.get("plans_arrived", 0) for a in agents))
    delivered = int(sum(a.get("plans_delivered", 0) for a in agents))
    out["messages_delivered"] = delivered
    out["realised_loss"] = None if arrived == 0 else 1.0 - delivered / arrived
    out["silent_neighbour_steps"] = int(sum(a["silent_steps"] for a in agents))
    out["give_ways"] = int(sum(a.get("give_ways", 0) for a in agents))
    out["formation_releases"] = int(sum(a.get("formation_releases", 0) for a in agents))
    out["listening_steps"] = int(sum(a.get("listening_steps", 0) for a in agents))
    out["overdue_steps"] = int(sum(a.get("overdue_steps", 0) for a in agents))
    out["agent_runs"] = len(agents)
    out["wall_time_s"] = float(wall_time)
    return out


def plan_counts(transport) -> tuple[int, int]:
    """Plan messages that arrived at ``transport``'s endpoint and those delivered.

    Parameters
    ----------
    transport : a transport with an ``inbox`` (``transport.Inbox``)
    """
    arrived, delivered = transport.inbox.counts()
    a = sum(v for k, v in arrived.items() if k.split("/")[-2] == "plan")
    d = sum(v for k, v in delivered.items() if k.split("/")[-2] == "plan")
    return a, d


def agent_record(agent: Agent) -> dict:
    """``agent.stats`` as a dict with its endpoint's plan counts.

    Parameters
    ----------
    agent : the agent
    """
    out = agent.stats.to_dict()
    out["robot"] = agent.robot
    out["plans_arrived"], out["plans_delivered"] = plan_counts(agent.transport)
    return out


def random_phases(seed: int, robots: int, dt: float) -> np.ndarray:
    """Each agent's phase offset, uniform in [0, dt), from ``seed``.

    Parameters
    ----------
    seed : seed of the draw
    robots : number of agents
    dt : the control period (s)
    """
    return np.random.default_rng([int(seed), 0x5A5E]).uniform(0.0, dt, robots)


def run_virtual(
    scenario: Scenario,
    faults: FaultConfig | None = None,
    seed: int = 0,
    noise: ProcessNoise | None = None,
    max_message_age: float | None = None,
    factory=None,
    kills: dict[int, float] | None = None,
    restarts: dict[int, float] | None = None,
    rate: float = WORLD_RATE_HZ,
    swarm: str = "swarm",
    margin: float = ASYNC_MARGIN_M,
    fail_every: int = 0,
) -> tuple[dict, World, dict[int, Agent]]:
    """The asynchronous run on a virtual clock, in one process.

    Parameters
    ----------
    scenario : the scenario (no formation events)
    faults : loss, delay and jitter of the robot-to-robot plan links (seeded per link)
    seed : seed of the phases (and of the faults when ``faults.seed`` is 0)
    noise : process noise of the world
    max_message_age : the agents' stale limit (s), 1 s by default
    factory : controller class, ``SQPController`` by default
    kills : robot -> time (s) its agent dies (it stops stepping and sending)
    restarts : robot -> time (s) a new agent takes it over (a fresh controller)
    rate : the world's rate (Hz)
    swarm : swarm name of the key expressions
    margin : added to every controller's safety distance (m; ``make_agent``)
    fail_every : every ``fail_every``-th step of every controller raises (0: never)

    Returns
    -------
    metrics : ``aggregate`` of the world's metrics and every agent's statistics
    world : the ``World``
    agents : robot -> its last ``Agent``

    Each step takes no virtual time, so there are no deadline misses here; a command
    reaches the world at its next substep (within 1 / rate).
    """
    check_runtime_scenario(scenario)
    wall = time.perf_counter()
    faults = faults or FaultConfig()
    if faults.seed == 0 and seed:
        faults = replace(faults, seed=int(seed))
    M = len(scenario.robots)
    dt = scenario.controller.mpc.dt
    kills, restarts = dict(kills or {}), dict(restarts or {})
    net = InProcessNetwork()
    world = World(scenario, net.endpoint("world"), swarm, rate, noise, hold_until=_hold(restarts))
    phases = random_phases(seed, M + len(restarts), dt)
    agents: dict[int, Agent] = {}
    records: list[dict] = []
    queue: list[tuple[float, int, int, int, int]] = []  # time, kind, who, tag, tick
    phase_of: dict[int, float] = {}
    EVENT, WORLD, AGENT = 0, 1, 2
    incarnation = {i: 0 for i in range(M)}

    def spawn(i: int, t: float, phase: float) -> None:
        ep = net.endpoint(f"agent/{i}/{incarnation[i]}", faults)
        agents[i] = make_agent(
            scenario,
            i,
            ep,
            swarm,
            phase,
            0.0,
            max_message_age,
            factory,
            margin,
            fail_every=fail_every,
            restarted=incarnation[i] > 0,
        )
        phase_of[i] = phase
        j = math.ceil((t - phase) / dt - 1e-9)
        heapq.heappush(queue, (phase + j * dt, AGENT, i, incarnation[i], j))

    world.start(0.0)
    for i in range(M):
        spawn(i, 0.0, float(phases[i]))
    for n, (i, t) in enumerate(sorted(kills.items())):
        heapq.heappush(queue, (t, EVENT, -1 - i, n, 0))
    for n, (i, t) in enumerate(sorted(restarts.items())):
        heapq.heappush(queue, (t, EVENT, M + i, M + n, 0))
    heapq.heappush(queue, (world.h, WORLD, 0, 1, 0))
    while queue and not world.done():
        t, kind, who, tag, j = heapq.heappop(queue)
        net.advance(max(t, net.time))
        if kind == WORLD:
            world.advance(t)
            heapq.heappush(queue, ((tag + 1) * world.h, WORLD, 0, tag + 1, 0))
        elif kind == EVENT and who < 0:  # kill
            i = -1 - who
            if i in agents:
                records.append(agent_record(agents.pop(i)))
                incarnation[i] += 1
        elif kind == EVENT:  # restart
            i = who - M
            if i in agents:
                records.append(agent_record(agents.pop(i)))
            incarnation[i] += 1
            spawn(i, t, float(phases[tag]))
        elif who in agents and tag == incarnation[who]:
            agents[who].step_once(t)
            heapq.heappush(queue, (phase_of[who] + (j + 1) * dt, AGENT, who, tag, j + 1))
    records.extend(agent_record(a) for a in agents.values())
    return aggregate(world.metrics(), records, time.perf_counter() - wall), world, agents


def _hold(restarts: dict[int, float]) -> float:
    """How long a world keeps running for robots still to be restarted (s)."""
    return max(restarts.values(), default=0.0) + 1.0 if restarts else 0.0


def world_process(
    scenario: Scenario,
    transport,
    swarm: str,
    rate: float = WORLD_RATE_HZ,
    noise: ProcessNoise | None = None,
    hold_until: float = 0.0,
    start_timeout: float = 60.0,
    stop=None,
    trace=None,
) -> dict | None:
    """The plant as its own process: wait for every agent, start, run, publish the stop.

    Parameters
    ----------
    scenario : the scenario (no formation events)
    transport : an open ``ZenohTransport``
    swarm : swarm name of the key expressions
    rate : the world's rate (Hz)
    noise : process noise
    hold_until : see ``World``
    start_timeout : how long to wait for the agents' liveliness tokens (s)
    stop : a ``threading.Event`` that ends the run early (a signal), or None
    trace : path to write the true trajectory to (``World.save_trace``), or None

    Returns
    -------
    ``World.metrics()``, or None when stopped before the start. The start message
    (``ctl/start``: JSON with ``t0`` on the shared clock) is published 0.3 s before t0 and
    again every 0.2 s, for late and restarted agents; ``ctl/stop`` is published when the
    run ends, however it ends.
    """
    import threading

    from sqp_formation.runtime import zenoh_transport as zt

    check_runtime_scenario(scenario)
    stop = stop or threading.Event()
    world = World(scenario, transport, swarm, rate, noise, hold_until=hold_until)
    M = len(scenario.robots)
    stop_key, start_key = zt.control_key(swarm, "stop"), zt.control_key(swarm, "start")
    transport.subscribe(stop_key)
    transport.declare_alive(zt.alive_key(swarm, "world"))
    wanted = {zt.alive_key(swarm, f"agent/{i}") for i in range(M)}
    try:
        if not transport.wait_alive(wanted, timeout=start_timeout, stop=stop):
            if stop.is_set():
                return None
            missing = sorted(k.rsplit("/", 2)[-1] for k in wanted - transport.alive())
            raise ConfigError(
                "world", f"agents {', '.join(missing)} not connected after {start_timeout:g} s"
            )
        t0 = transport.now() + 0.3  # the start message arrives before t0
        start = json.dumps({"t0": t0, "robots": M}).encode()
        transport.publish(start_key, start)
        while transport.now() < t0 and not stop.is_set():
            time.sleep(0.01)
        world.start(t0)
        last_start = t0
        while not world.done() and not stop.is_set():
            if transport.latest(stop_key) is not None:
                break
            now = transport.now()
            world.advance(now)
            if now - last_start >= 0.2:
                transport.publish(start_key, start)
                last_start = now
            time.sleep(max(world.next_due() - transport.now(), 0.0))
    finally:
        transport.publish(stop_key, b"world done")
    if trace is not None:
        world.save_trace(trace)
    return world.metrics()

"""Closed-loop simulation: controllers in the loop with the true nonlinear model."""

from collections.abc import Callable

import numpy as np

from sims.formation_spec import FormationPlan, plan_formation
from sims.noise import ProcessNoise
from sims.parallel import controller_group
from sims.run_log import QP_CLASSES, FormationPhase, RunLog
from sims.scenario import Scenario
from sqp_formation.controller import SQPController
from sqp_formation.errors import ConfigError
from sqp_formation.model import make_model
from sqp_formation.obstacles import Obstacle, obstacle_arrays

MAX_STEPS = 10**7
"""Most control steps a run may have (its logs are allocated up front)."""
STALL_PROGRESS_M = 0.1  # summed distance-to-goal gain (m) that counts as progress


def obstacles_at(obstacles, t: float) -> list[Obstacle]:
    """Obstacles as they are at time t (s), each moved at its constant velocity."""
    return [ob.at(t) for ob in obstacles]


def simulate(
    scenario: Scenario,
    controller_factory: Callable | None = None,
    stop_when_reached: bool = True,
    noise: ProcessNoise | None = None,
    stall_timeout_s: float | None = None,
    workers: int = 1,
) -> RunLog:
    """Run ``scenario`` in closed loop until all robots reach their goals or time is up.

    Synchronous and distributed (thesis Algorithm 1): at step k every robot reads the
    messages its neighbours sent at k-1, solves its own problem with the obstacles as they
    are now, and shares its new plan; then every command is applied to the true model
    (eq. 4.5) for one period, plus the process noise. A formation (``scenario.formation``)
    gives the robots slot goals and formation neighbours at the start and at each event;
    a removed robot stops (and stops sharing) and is out of the run from then on. A run
    has reached when every robot is within the goal tolerance and, with a formation,
    every edge is within 5 % of its length.

    Parameters
    ----------
    scenario : the robots, obstacles, controller settings, formation and events
    controller_factory : ``f(config, goal, robot_id) -> controller`` with a
        ``step(state, obstacles, messages, k)`` method; ``SQPController`` by default
    stop_when_reached : end the run at the step all robots have reached (else run the
        scenario's duration)
    noise : process noise (``sims.noise``); none by default
    stall_timeout_s : end an unreached run early once the robots' summed distance to their
        goals has not improved by ``STALL_PROGRESS_M`` for this long (s); the log's
        ``stalled_step`` says when. ``None`` (default) runs to the scenario's duration.
    workers : processes that step the robots: 1 (default) steps them here, one after
        another; W > 1 splits them into W contiguous groups, each in a worker process of
        its own (``sims.parallel``), and gives the same log bit for bit but for the
        measured ``step_time`` and ``solver_time``. The factory must then pickle (the
        default, or a module-level class or function), else ValueError. The workers are
        spawned and import the calling script, so a script calls this under ``if
        __name__ == "__main__":`` (Python's rule for ``multiprocessing``).
    """
    cfg = scenario.controller
    factory = controller_factory or SQPController
    model = make_model(cfg)
    dt, N = cfg.mpc.dt, cfg.mpc.horizon
    M = len(scenario.robots)
    goals = np.array([r.goal for r in scenario.robots], dtype=float)
    noise = noise or ProcessNoise(0, 0)
    span = scenario.duration / dt if dt > 0 else np.inf
    if not span <= MAX_STEPS:  # inf and NaN too: the logs are preallocated
        raise ConfigError(
            "duration", f"{scenario.duration:g} s at dt {dt:g} s is over {MAX_STEPS} control steps"
        )
    steps = int(np.ceil(span - 1e-9))
    states = np.zeros((steps + 1, M, model.nx))
    states[0] = [r.start for r in scenario.robots]
    commands = np.zeros((steps, M, model.nu))
    plans = np.zeros((steps, M, N + 1, model.nx))
    plans[:] = states[0][None, :, None, :]
    step_time = np.full((steps, M), np.nan)
    solver_time = np.full((steps, M), np.nan)
    fallbacks = np.zeros((steps, M), dtype=bool)
    statuses = np.full((steps, M), "", dtype=object)
    slack = np.full((steps, M, len(QP_CLASSES)), np.nan)
    multipliers = np.full((steps, M, len(QP_CLASSES)), np.nan)
    infeasible = np.zeros((steps, M), dtype=int)
    active = np.ones((steps + 1, M), dtype=bool)
    centres0, velocities, radii = obstacle_arrays(scenario.obstacles)
    phases: list[FormationPhase] = []
    events = list(scenario.events)
    reached_step = stalled_step = None
    stall_steps = None if stall_timeout_s is None else int(np.ceil(stall_timeout_s / dt))
    best_distance, best_step = np.inf, 0
    messages: list = []  # sent at the previous step
    packages = message_bytes = 0
    k = 0
    with controller_group(cfg, goals, factory, workers) as controllers:
        if scenario.formation is not None:
            plan = plan_formation(scenario.formation, states[0, :, :2], np.arange(M))
            goals = _apply_formation(plan, controllers, goals, scenario)
            phases.append(FormationPhase(0.0, plan.edges, plan.lengths))
        for k in range(steps):
            now = k * dt
            while events and events[0].time <= now + 1e-9:
                event = events.pop(0)
                goals = _apply_event(event, scenario, controllers, states[k], active[k], goals)
                active[k:] = active[k]
                plan_edges, plan_lengths = _current_graph(controllers, active[k])
                phases.append(FormationPhase(now, plan_edges, plan_lengths))
            if _run_complete(states[k], goals, active[k], scenario.goal_tolerance, phases, events):
                reached_step = k
                if stop_when_reached:
                    break
            if stall_steps is not None and not events:
                distance = _goal_distance(states[k], goals, active[k])
                if distance < best_distance - STALL_PROGRESS_M:
                    best_distance, best_step = distance, k
                elif k - best_step >= stall_steps:
                    stalled_step = k
                    break
            seen = obstacles_at(scenario.obstacles, now)
            results = controllers.step(k, states[k], seen, messages, active[k])
            sent = []
            for i, res in enumerate(results):
                if not active[k, i]:
                    plans[k, i] = states[k, i]  # a removed robot holds where it left
                    continue
                commands[k, i] = res.command
                plans[k, i] = res.plan_states
                step_time[k, i] = res.step_time
                solver_time[k, i] = res.solver_time
                fallbacks[k, i] = res.used_fallback
                statuses[k, i] = res.status.value
                _record_classes(res, slack[k, i], multipliers[k, i])
                infeasible[k, i] = getattr(res, "infeasible_qps", 0)
                if res.message is not None:
                    sent.append(res.message)
                    packages, message_bytes = res.message.packages, res.message.nbytes
            moved = model.step(states[k], commands[k]) + noise.displacement(dt, M, model.nx)
            states[k + 1] = np.where(active[k][:, None], moved, states[k])
            messages = sent
        else:
            k = steps
            if _run_complete(states[k], goals, active[k], scenario.goal_tolerance, phases, events):
                reached_step = k
    T = k  # steps taken
    times = dt * np.arange(T + 1)
    centres = centres0[None] + velocities[None] * times[:, None, None]
    ran = ~np.isnan(step_time[:T])
    return RunLog(
        name=scenario.name,
        dt=dt,
        times=times,
        states=states[: T + 1],
        commands=commands[:T],
        plans=plans[:T],
        goals=goals,
        obstacle_centres=centres,
        obstacle_radii=radii,
        robot_radius=cfg.robot.radius,
        safety_radius=cfg.robot.safety_radius,
        step_time=step_time[:T][ran],
        solver_time=solver_time[:T][ran],
        fallbacks=fallbacks[:T],
        statuses=statuses[:T],
        reached_step=reached_step,
        map_bounds=cfg.mpc.map_bounds,
        shared_indices=cfg.avoidance.policy.indices(N),
        shared_packages=packages,
        message_bytes=message_bytes,
        noise_level=noise.level,
        seed=noise.seed,
        solver=cfg.solver.backend,
        active=active[: T + 1],
        formation=tuple(phases),
        stalled_step=stalled_step,
        slack=slack[:T],
        multipliers=multipliers[:T],
        infeasible_qps=infeasible[:T],
        relaxation_modes=tuple(getattr(cfg.relaxation, c).mode for c in QP_CLASSES),
        v_max=cfg.mpc.v_max,
        formation_band=cfg.formation.band,
    )


def _record_classes(res, slack_row: np.ndarray, multiplier_row: np.ndarray) -> None:
    """Write a step's per-class slack and multipliers (``QP_CLASSES`` order) into the log's
    rows (4,), leaving NaN where the result has no value."""
    slack, multipliers = getattr(res, "slack", {}), getattr(res, "multipliers", {})
    for c, name in enumerate(QP_CLASSES):
        if name in slack:
            slack_row[c] = slack[name]
        if name in multipliers:
            multiplier_row[c] = multipliers[name]


def _goal_distance(states: np.ndarray, goals: np.ndarray, active) -> float:
    """Summed distance of the active robots to their goals (m)."""
    return float(np.linalg.norm(states[active, :2] - goals[active, :2], axis=1).sum())


def _apply_formation(plan: FormationPlan, controllers, goals, scenario) -> np.ndarray:
    """Give the planned robots their slot goals and formation neighbours."""
    goals = goals.copy()
    spec = scenario.formation
    heading = spec.orientation if spec.orientation is not None else None
    for row, i in enumerate(plan.robots):
        if plan.goals is not None:
            goals[i, :2] = plan.goals[row]
            if goals.shape[1] == 3 and heading is not None:
                goals[i, 2] = heading
            controllers[i].set_goal(goals[i])
        neighbours = {}
        for (a, b), d in zip(plan.edges, plan.lengths, strict=True):
            if a == i:
                neighbours[int(b)] = float(d)
            elif b == i:
                neighbours[int(a)] = float(d)
        controllers[i].set_formation(neighbours)
    return goals


def _apply_event(event, scenario, controllers, states, active, goals) -> np.ndarray:
    """Carry out a reshape or remove event; ``active`` (M,) is updated in place."""
    if event.kind == "remove":
        active[event.robot] = False
        controllers[event.robot].set_formation({})
        shape = scale = None
    else:
        shape, scale = event.shape, event.scale
    ids = np.flatnonzero(active)
    plan = plan_formation(scenario.formation, states[ids, :2], ids, shape=shape, scale=scale)
    return _apply_formation(plan, controllers, goals, scenario)


def _current_graph(controllers, active) -> tuple[np.ndarray, np.ndarray]:
    """The formation graph as the controllers now hold it: edges (E, 2), lengths (E,)."""
    edges, lengths = [], []
    for i, ctl in enumerate(controllers):
        if not active[i]:
            continue
        for j, d in ctl.formation.items():
            if i < j and active[j]:
                edges.append((i, j))
                lengths.append(d)
    return np.array(edges, dtype=int).reshape(-1, 2), np.array(lengths, dtype=float)


def _in_shape(states: np.ndarray, phases, tolerance: float = 0.05) -> bool:
    """Every edge of the formation in force within ``tolerance`` of its length (relative)."""
    if not phases or not phases[-1].edges.size:
        return True
    e = phases[-1].edges
    d = np.linalg.norm(states[e[:, 0], :2] - states[e[:, 1], :2], axis=1)
    return bool(np.all(np.abs(d - phases[-1].lengths) <= tolerance * phases[-1].lengths))


def _run_complete(
    states: np.ndarray, goals: np.ndarray, active, tolerance: float, phases, events=()
) -> bool:
    """Whether the run has reached its end: every ``active`` robot within ``tolerance`` (m)
    of its goal, in the formation's shape (the last of ``phases``), and no event to come."""
    return (
        _all_reached(states, goals, active, tolerance) and _in_shape(states, phases) and not events
    )


def _all_reached(states: np.ndarray, goals: np.ndarray, active, tolerance: float) -> bool:
    err = np.linalg.norm(states[:, :2] - goals[:, :2], axis=1)
    return bool(np.all(err[active] < tolerance))

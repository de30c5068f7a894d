"""Closed-loop simulation: controllers in the loop with the true nonlinear model."""

from collections.abc import Callable

import numpy as np

from sims.noise import ProcessNoise
from sims.run_log import RunLog
from sims.scenario import Scenario
from sqp_formation.controller import SQPController, make_model
from sqp_formation.obstacles import Obstacle, obstacle_arrays


def obstacles_at(obstacles, t: float) -> list[Obstacle]:
    """Obstacles as they are at time t (s), each moved at its constant velocity."""
    return [ob.at(t) for ob in obstacles]


def simulate(
    scenario: Scenario,
    controller_factory: Callable | None = None,
    stop_when_reached: bool = True,
    noise: ProcessNoise | None = None,
) -> RunLog:
    """Run ``scenario`` in closed loop until all robots reach their goals or time is up.

    Synchronous and distributed (thesis Algorithm 1): at step k every robot reads the
    messages its neighbours sent at k-1, solves its own problem with the obstacles as they
    are now, and shares its new plan; then every command is applied to the true model
    (eq. 4.5) for one period, plus the process noise.

    Parameters
    ----------
    controller_factory : ``f(config, goal, robot_id) -> controller`` with a
        ``step(state, obstacles, messages, k)`` method; ``SQPController`` by default
    noise : process noise (``sims.noise``); none by default
    """
    cfg = scenario.controller
    factory = controller_factory or SQPController
    model = make_model(cfg)
    dt, N = cfg.mpc.dt, cfg.mpc.horizon
    M = len(scenario.robots)
    goals = np.array([r.goal for r in scenario.robots], dtype=float)
    controllers = [factory(cfg, goal, i) for i, goal in enumerate(goals)]
    noise = noise or ProcessNoise(0, 0)
    steps = int(np.ceil(scenario.duration / dt - 1e-9))
    states = np.zeros((steps + 1, M, model.nx))
    states[0] = [r.start for r in scenario.robots]
    commands = np.zeros((steps, M, model.nu))
    plans = np.zeros((steps, M, N + 1, model.nx))
    step_time = np.zeros((steps, M))
    solver_time = np.zeros((steps, M))
    fallbacks = np.zeros((steps, M), dtype=bool)
    statuses = np.empty((steps, M), dtype=object)
    centres0, velocities, radii = obstacle_arrays(scenario.obstacles)
    reached_step = None
    messages: list = []  # sent at the previous step
    packages = message_bytes = 0
    k = 0
    for k in range(steps):
        if _all_reached(states[k], goals, scenario.goal_tolerance):
            reached_step = k
            if stop_when_reached:
                break
        seen = obstacles_at(scenario.obstacles, k * dt)
        sent = []
        for i, ctl in enumerate(controllers):
            res = ctl.step(states[k, i], seen, messages, k)
            if res.message is not None:
                sent.append(res.message)
                packages, message_bytes = res.message.packages, res.message.nbytes
            commands[k, i] = res.command
            plans[k, i] = res.plan_states
            step_time[k, i] = res.step_time
            solver_time[k, i] = res.solver_time
            fallbacks[k, i] = res.used_fallback
            statuses[k, i] = res.status.value
        states[k + 1] = model.step(states[k], commands[k]) + noise.displacement(dt, M, model.nx)
        messages = sent
    else:
        k = steps
        if _all_reached(states[k], goals, scenario.goal_tolerance):
            reached_step = k
    T = k  # steps taken
    times = dt * np.arange(T + 1)
    centres = centres0[None] + velocities[None] * times[:, None, None]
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
        step_time=step_time[:T],
        solver_time=solver_time[:T],
        fallbacks=fallbacks[:T],
        statuses=statuses[:T],
        reached_step=reached_step,
        map_bounds=cfg.mpc.map_bounds,
        shared_indices=cfg.avoidance.policy.indices(N),
        shared_packages=packages,
        message_bytes=message_bytes,
        noise_level=noise.level,
        seed=noise.seed,
    )


def _all_reached(states: np.ndarray, goals: np.ndarray, tolerance: float) -> bool:
    err = np.linalg.norm(states[:, :2] - goals[:, :2], axis=1)
    return bool(np.all(err < tolerance))

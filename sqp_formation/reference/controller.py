"""``ReferenceController``: the per-robot MPC solved as the nonlinear program, each step.

It has the interface of ``SQPController`` (constructor, ``step``, ``set_goal``, ``reset``,
``set_formation``, ``plan``), so ``sims.simulator.simulate(...,
controller_factory=ReferenceController)`` runs it in closed loop. As in the convex
controller, a failure with a previous plan is retried once from holding still
(``StepResult.recovered``); if that fails too, the fallback is the convex controller's:
the previous plan shifted one step with a braking tail, re-predicted from the measured
state in the world-velocity inputs, or braking when none is left. With the safety layer
on (``AvoidanceConfig.layered``) its first step is kept in the buffered cell as the convex
controller's is, so the two run the same safety stack in closed loop.
"""

import time
from collections.abc import Sequence

import numpy as np

from linearize import to_polar, to_world_velocity
from linearize.angles import wrap_angle
from sqp_formation.config import ControllerConfig
from sqp_formation.controller_base import ControllerBase
from sqp_formation.errors import ConfigError
from sqp_formation.messages import PlanMessage
from sqp_formation.obstacles import Obstacle
from sqp_formation.problem import StepInputs, gather
from sqp_formation.results import StepResult
from sqp_formation.safety import SafetyLayer
from sqp_formation.truth import make_cost, violations

from .initial_guess import shifted_guess, untangle_rest
from .rows import build_rows
from .solve import NLPSettings, solve_nlp
from .step_problem import StepProblem, robot_constraints
from .transcriptions import NLP_CLASSES


class ReferenceController(ControllerBase):
    """The per-robot MPC as the original nonlinear program, solved by SLSQP each step.

    Parameters
    ----------
    config : ControllerConfig, fixed for the controller's life (``sqp`` and the OSQP
        settings but ``residual_tolerance`` and ``max_abs_value`` do not apply)
    goal : (nx,) goal state q_goal
    robot_id : this robot's id in the messages it sends
    backend : ignored (accepted so that a factory for ``SQPController`` fits)
    solver : ``"slsqp"`` (scipy) or ``"ipopt"`` (needs cyipopt, which is optional)
    maxiter : iteration limit of the NLP solver
    ftol : SLSQP's accuracy goal, relative to the initial guess's cost (ipopt: ``tol``)
    blas_threads : threads the BLAS libraries may use during a solve (restored after);
        None leaves them alone
    accept_stalled : use a point SLSQP's line search stalled at (exit mode 8) when it
        passes the residual check, as SOLVED_INACCURATE; False treats it as NUMERICAL_ERROR
    transcription : ``"multiple_shooting"`` (states are variables, eq. 4.5 as equality
        constraints) or ``"single_shooting"`` (states eliminated by the rollout)

    Attributes
    ----------
    model : the true model (``PolarKinematics`` or ``SingleIntegrator``)
    nx, nu, horizon : state and input dimensions, N
    u_min, u_max : (nu,) bounds of the model's inputs; every command lies within them
    settings : the ``NLPSettings`` built from the solver arguments
    """

    def __init__(
        self,
        config: ControllerConfig,
        goal: Sequence[float],
        robot_id: int = 0,
        backend=None,
        *,
        solver: str = "slsqp",
        maxiter: int = 300,
        ftol: float = 1e-9,
        blas_threads: int | None = 1,
        accept_stalled: bool = True,
        transcription: str = "multiple_shooting",
    ):
        settings = NLPSettings(solver, maxiter, ftol, blas_threads, bool(accept_stalled))
        if transcription not in NLP_CLASSES:
            raise ConfigError(
                "transcription", f"must be one of {tuple(NLP_CLASSES)}, got {transcription!r}"
            )
        self._setup(config, robot_id)
        self.safety = SafetyLayer.from_config(config, self.robot_id)
        self.settings = settings
        self.transcription = transcription
        self.set_goal(goal)
        self.reset()

    # -- the control step ------------------------------------------------------------------
    def problem(
        self,
        state: Sequence[float],
        obstacles: Sequence[Obstacle] = (),
        messages: Sequence[PlanMessage] = (),
        k: int | None = None,
    ) -> StepProblem:
        """The constraints and formation targets ``step`` would use now (no side effects).

        Parameters
        ----------
        state : (nx,) measured state
        obstacles : the obstacles as seen now
        messages : the neighbours' messages as received
        k : control step (default: the controller's own count)
        """
        state = self._check_state(state)
        k = self._step_index(k)
        obstacles, messages = self._received(obstacles, messages)
        X0, _ = self._initial_guess(state)
        return self._problem(gather(self, state, obstacles, messages, k), X0)

    def step(
        self,
        state: Sequence[float],
        obstacles: Sequence[Obstacle] = (),
        messages: Sequence[PlanMessage] = (),
        k: int | None = None,
    ) -> StepResult:
        """Solve the NLP for the measured ``state`` (nx,) at control step ``k``.

        Arguments and result as ``SQPController.step``; ``qp_iterations`` counts the NLP
        solver's iterations, ``sqp_iterations`` the NLP solves (1, or 2 after a recovery
        solve), ``solver_time`` = ``solve_time`` the time inside the NLP solver (s).

        Parameters
        ----------
        state : (nx,) measured state
        obstacles : the obstacles as seen now; moving ones are predicted at constant
            velocity
        messages : the neighbours' messages as received
        k : control step (default: the controller's own count)
        """
        t_start = time.perf_counter()
        state = self._check_state(state)
        k = self._step_index(k)
        obstacles, messages = self._received(obstacles, messages)
        gathered = gather(self, state, obstacles, messages, k)
        X0, U0 = self._initial_guess(state)
        problem = self._problem(gathered, X0)
        status, X, U, iterations, solver_time = self._solve(state, problem, X0, U0)
        solves, recovered = 1, False
        if not status.usable and self._states is not None:
            # as the convex controller: once more from holding still at the measured state
            X0, U0 = self._initial_guess(state, hold=True)
            problem = self._problem(gathered, X0)
            status, X, U, its, t = self._solve(state, problem, X0, U0)
            solves, recovered = 2, True
            iterations += its
            solver_time += t

        if status.usable:
            fallback, states, inputs = None, X, U
        else:
            fallback, states, inputs = self._fallback_plan(state)
        if self.safety is not None:
            states, inputs = self._layered_plan(state, states, inputs, gathered, k)
        command = self._safe_command(inputs[0])
        inputs[0] = command
        self._states, self._inputs = states, inputs
        self._last_command = command
        self._send(self.config.avoidance.policy, k, states, self.horizon)
        violated = violations(
            self.config,
            states,
            gathered.predicted,
            gathered.radii,
            problem.robots,
            problem.formation,
        )
        violated.pop("formation", None)
        return StepResult(
            command=command.copy(),
            plan_states=states.copy(),
            plan_inputs=inputs.copy(),
            status=status,
            fallback=fallback,
            qp_iterations=iterations,
            sqp_iterations=solves,
            step_time=time.perf_counter() - t_start,
            solver_time=solver_time,
            solve_time=solver_time,
            violations=violated,
            recovered=recovered and status.usable,
            message=self._sent,
            neighbours=problem.neighbours.count,
        )

    # -- pieces of the step ----------------------------------------------------------------
    def _problem(self, gathered: StepInputs, X0: np.ndarray) -> StepProblem:
        """The step's problem: the gathered obstacles given a slot, neighbours and formation
        targets (``problem.gather``, as the convex controller), and the robot constraints
        around the initial guess's positions ``X0[1:]``."""
        neighbours = gathered.neighbours
        robots = robot_constraints(self.config, self.robot_id, neighbours, X0[1:, :2])
        return StepProblem(
            gathered.slot_centres, gathered.slot_radii, robots, gathered.formation, neighbours
        )

    def _initial_guess(self, state, hold: bool = False) -> tuple[np.ndarray, np.ndarray]:
        plan = None if self._states is None or hold else (self._states, self._inputs)
        last_phi = self._last_command[1] if self.polar else None
        return shifted_guess(state, plan, self.horizon, self.nu, last_phi)

    def _solve(self, state, problem: StepProblem, X0, U0):
        """One NLP solve -> (status, states, inputs, iterations, solver time)."""
        config = self.config
        cost = make_cost(config, self.goal, self._last_command, problem.formation)
        single = self.transcription == "single_shooting"
        rows = build_rows(config, problem, state, self.nu, hard_map_rows=single)
        nlp = NLP_CLASSES[self.transcription](config, self.model, state, cost, rows)
        U0 = untangle_rest(cost, X0, U0, config.mpc.speed_floor)
        solution = solve_nlp(nlp, nlp.pack(X0, U0), self.settings, config.solver)
        return self._unpacked(nlp, solution)

    def _unpacked(self, nlp, solution):
        """A solve's (status, states, inputs, iterations, solver time): the plan (N+1, nx),
        (N, nu) unpacked from ``solution.z``, φ wrapped and the inputs clipped to the
        model's bounds; None, None when the solve gave no point."""
        if solution.z is None:
            return solution.status, None, None, solution.iterations, solution.solver_time
        X, U, _ = nlp.unpack(solution.z)
        U = U.copy()
        if self.polar:
            U[:, 1] = wrap_angle(U[:, 1])
        U = np.clip(U, self.u_min, self.u_max)
        return solution.status, X.copy(), U, solution.iterations, solution.solver_time

    def _layered_plan(self, state, states, inputs, gathered, k: int):
        """The plan (states (N+1, nx), the model's inputs (N, nu)) with its first step kept
        by the safety layer, as the convex controller's: where the layer changes the first
        world velocity, that input is replaced and the plan flown again from it with the
        true model (whose first step moves by exactly dt times that velocity, eq. 4.5)."""
        first = inputs[:1]
        if self.polar:
            first = to_world_velocity(state[2:3], first)
        first, changed = self._layered(state, first, gathered, k)
        if not changed:
            return states, inputs
        inputs = inputs.copy()
        inputs[0] = to_polar(state[2], first[0], inputs[0, 1]) if self.polar else first[0]
        return self._fly(self.model, state, inputs), inputs

    def _fallback_plan(self, state) -> tuple[str, np.ndarray, np.ndarray]:
        """``SQPController``'s fallback: the previous plan's internal inputs shifted one
        step with a braking tail, re-predicted from the measured state; braking when none
        is left. Returns (kind, states (N+1, nx), the model's inputs (N, nu))."""
        previous = self._inputs
        if previous is not None and self.polar:  # the convex one keeps world velocities
            previous = to_world_velocity(self._states[:-1, 2], previous)
        kind, states, internal = self._braking_plan(state, previous)
        if self.polar:
            return kind, states, to_polar(states[:-1, 2], internal, self._last_command[1])
        return kind, states, internal


__all__ = ["ReferenceController"]

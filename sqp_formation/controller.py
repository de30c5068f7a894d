"""One robot's convexified sequential-QP MPC.

A control step, top to bottom (``SQPController.step``), in three parts:

1. **gather**: the measured state and the neighbours' messages come in (any sequence; a
   simulator hands its robots one shared ``messages.MessageBatch``); the obstacles
   are predicted over the horizon and the nearest given a slot, the messages are aligned
   to my prediction times (``neighbours.gather_neighbours``, the formation neighbours'
   plans);
2. **drive**: the driver (``drivers``: real-time iteration or trust-region SQP, by
   ``SQPConfig.mode``) linearises around the previous plan shifted one step, starting at
   the measured state: every term of the convexified problem (``terms``: tracking, input
   bounds or trust region, polar input costs, speed polygon, obstacle and robot
   half-planes, formation) writes its values into a QP whose structure the terms fixed at
   setup; OSQP is updated with values only, warm-started and solved; the status and our
   own residual check decide whether the solution is used;
3. **commit**: the plan (or the documented fallback: the previous plan shifted, then
   braking) gives the command u_0, and my plan is packed into the message I share.

The singularity at rest. In the thesis's inputs [v, phi, omega] the model (eq. 4.5) loses
the phi column of its Jacobian at v = 0, so a QP linearised at rest cannot see that the
velocity direction matters and a robot whose goal is beside or behind it would stall.
Internally the controller therefore uses the world-frame velocity w = [a, b, omega]
(``linearize.parametrisation``), in which eq. 4.5 is linear and has no singularity. The
thesis's costs on phi, Delta v and Delta phi become Gauss–Newton terms
(``terms.polar``); commands and plans are reported in the thesis's inputs.
"""

import time
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from linearize import linearize_dynamics, to_polar, velocity_directions
from sqp_formation import truth
from sqp_formation.config import ControllerConfig
from sqp_formation.controller_base import ControllerBase
from sqp_formation.drivers import DRIVERS, Drive, TermSetup
from sqp_formation.drivers.base import Operations
from sqp_formation.errors import ConfigError
from sqp_formation.messages import PlanMessage
from sqp_formation.mpc_qp import MPCQuadraticProgram
from sqp_formation.neighbours import NeighbourPlans
from sqp_formation.obstacles import Obstacle
from sqp_formation.osqp_backend import OSQPBackend, QPSolution, check_solution
from sqp_formation.problem import StepInputs, gather
from sqp_formation.results import StepResult
from sqp_formation.safety import SafetyLayer
from sqp_formation.status import SolveStatus
from sqp_formation.subproblem import ConvexSubproblem, HalfPlaneTerms
from sqp_formation.terms import LinearisationPoint, assemble, declare_all

# the step's phase clocks (s): linearise, write, back-end call
_LINEARISE, _WRITE, _BACKEND = range(3)
# 0-d float64 constants: numpy converts a Python float operand on every call, these it does not
_ZERO = np.array(0.0)
_ONE = np.array(1.0)
_TINY_SPEED = np.array(1e-12)
# a world-coordinate answer with these statuses is solved again centred on the robot
_CENTRED_AGAIN = (SolveStatus.RESIDUAL_CHECK_FAILED, SolveStatus.NUMERICAL_ERROR)


def _native_backend(name: str):
    """The back-end factory ``f(qp, solver_config)`` for ``SolverConfig.backend``: our
    persistent OSQP, PIQP or OSQP-then-PIQP back-ends, else qpsolvers' solver of that name.

    Raises
    ------
    ConfigError : ``backend`` names PIQP (``"piqp"``, ``"osqp+piqp"``) and PIQP is not
        installed
    """
    if name == "osqp":
        return OSQPBackend
    from sqp_formation.qpsolvers_backend import PIQP_BACKENDS, QpsolversBackend, piqp_installed

    if name not in PIQP_BACKENDS:
        return lambda qp, settings: QpsolversBackend(qp, settings, name)
    if not piqp_installed():
        raise ConfigError(
            "solver.backend", f"{name!r} needs PIQP: pip install 'sqp-formation[solvers]'"
        )
    if name == "piqp":
        from sqp_formation.piqp_backend import PIQPBackend

        return PIQPBackend
    from sqp_formation.handover_backend import HandoverBackend

    return HandoverBackend


def _dual_maps(qp: MPCQuadraticProgram) -> tuple:
    """Index maps of ``_class_duals``: the classes with rows, their rows concatenated and
    each class's first position; the same for the softened classes' slack variables."""
    with_rows = [(name, r) for name, (r, _) in qp.class_rows.items() if r.size]
    with_slack = [(name, v) for name, (_, v) in qp.class_rows.items() if v is not None and v.size]

    def concatenated(pairs):
        if not pairs:
            return (), np.zeros(0, int), np.zeros(0, int)
        sizes = [index.size for _, index in pairs]
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.intp)
        return tuple(n for n, _ in pairs), np.concatenate([i for _, i in pairs]), starts

    return (*concatenated(with_rows), *concatenated(with_slack))


def _shifted(rows: np.ndarray, first: np.ndarray | None = None) -> np.ndarray:
    """``rows`` (M, d) shifted one row up, the last repeated (a new array); its first row
    then ``first`` (d,) when given."""
    out = np.empty(rows.shape)
    out[:-1] = rows[1:]
    out[-1] = rows[-1]
    if first is not None:
        out[0] = first
    return out


class SQPController(ControllerBase, Operations):
    """Convexified MPC for one robot (thesis eq. 4.10, linearised each step).

    Parameters
    ----------
    config : ControllerConfig, fixed for the controller's life
    goal : (nx,) goal state q_goal
    robot_id : this robot's id in the messages it sends
    backend : optional QP back-end factory ``f(qp, solver_config)``; by default the one
        ``SolverConfig.backend`` names (``_native_backend``)

    Attributes
    ----------
    model : the true model (``PolarKinematics`` or ``SingleIntegrator``)
    u_min, u_max : (nu,) bounds of the model's inputs; every command lies within them
    driver : the SQP driver chosen by ``SQPConfig.mode``
    terms : the terms of the convexified problem, in QP order
    qp : the QP whose structure the terms declared
    safety : the safety layer on the applied command (``AvoidanceConfig.safety_layer``),
        or None
    """

    def __init__(
        self, config: ControllerConfig, goal: Sequence[float], robot_id: int = 0, backend=None
    ):
        self._setup(config, robot_id)
        mpc, N = config.mpc, self.horizon
        # bounds of the internal inputs: a, b within the speed disk's box, omega
        lo = -np.full(self.nu, mpc.v_max)
        if self.polar:
            lo[2] = -mpc.omega_max
        self._lo, self._hi = np.tile(lo, (N, 1)), np.tile(-lo, (N, 1))
        # the internal model is linear: its affine form never changes
        dynamics = linearize_dynamics(self.internal, np.zeros((N, self.nx)), np.zeros((N, self.nu)))
        setup = TermSetup(config, self.robot_id, self.nx, self.polar, dynamics, self._lo, self._hi)
        self.driver = DRIVERS[config.sqp.mode](setup)
        self.terms = self.driver.terms()
        self.qp = MPCQuadraticProgram(config, self.nx, self.nu, declare_all(self.terms, self.polar))
        self.backend = (backend or _native_backend(config.solver.backend))(self.qp, config.solver)
        # our back-ends check their answers themselves (``osqp_backend.check_solution``),
        # in the coordinates they solved in; a custom one's answer is checked here
        self._check_answers = backend is not None
        # configuration constants read every step (some are properties that build objects)
        self._policy = config.avoidance.policy
        self._v_max = mpc.v_max
        solver = config.solver
        self._robot_origin = solver.origin == "robot"
        # QP data beyond this size (m): OSQP's tolerance can exceed our residual check
        self._centred_beyond = (
            max(solver.residual_tolerance - solver.eps_abs, 0.0) / solver.eps_rel
            if solver.eps_rel > 0
            else np.inf
        )
        self.centred_retries = 0  # world-coordinate QPs solved again centred on the robot
        self._clock = [0.0, 0.0, 0.0]  # per-step phase clocks (s; ``_phases``)
        self._duals = _dual_maps(self.qp)
        self._violations = truth.Violations(config)
        self.safety = SafetyLayer.from_config(config, self.robot_id)
        self.set_goal(goal)
        self.reset()

    # -- state -----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the plan (its inputs internal), the warm start, the last applied input,
        the message, the step count, the formation neighbours, the last robot rows and the
        safety layer's first step."""
        super().reset()
        self._warm: tuple[np.ndarray, np.ndarray] | None = None
        self._last_robot_terms: HalfPlaneTerms | None = None

    @property
    def has_plan(self) -> bool:
        """Whether a previous plan exists to shift."""
        return self._states is not None

    @property
    def hold_restarts(self) -> int:
        """Steps the hold check linearised around holding still (``SQPConfig.hold_check``)."""
        return getattr(self.driver.hold_check, "restarts", 0)

    # -- the control step ----------------------------------------------------------------
    def step(
        self,
        state: Sequence[float],
        obstacles: Sequence[Obstacle] = (),
        messages: Sequence[PlanMessage] = (),
        k: int | None = None,
    ) -> StepResult:
        """Compute the command for the measured ``state`` (nx,) at control step ``k``.

        ``obstacles`` are as seen now; moving ones are predicted at constant velocity.
        ``messages`` are the neighbours' plans as received (sent at earlier steps; my own
        is ignored). ``k`` defaults to one more than the previous call's.
        """
        t_start = time.perf_counter()
        self._clock = [0.0, 0.0, 0.0]
        state = self._check_state(state)
        k = self._step_index(k)
        obstacles, messages = self._received(obstacles, messages)
        gathered = gather(self, state, obstacles, messages, k)
        xbar, wbar = self.start_point(state)
        drive = self.driver.drive(self, state, gathered, xbar, wbar)
        return self._commit(state, k, gathered, drive, t_start)

    def _commit(self, state, k: int, gathered: StepInputs, drive: Drive, t_start: float):
        """Keep the plan (or the fallback), send the command and the message."""
        slack, multipliers = {}, {}
        if drive.solution is not None:
            fallback, states, inputs = None, drive.states, drive.inputs
            self._warm = (drive.solution.x, drive.solution.y)
            slack, multipliers = self._class_duals(drive.solution)
        else:
            fallback, states, inputs = self._fallback_plan(state)
            self._warm = None
        if self.safety is not None:
            inputs, changed = self._layered(state, inputs, gathered, k)
            if changed:  # re-plan from the first input the robot will fly
                states = self._rollout(state, inputs)
        self._states, self._inputs = states, inputs
        model_inputs = self._model_inputs(states, inputs)
        command = self._safe_command(model_inputs[0])
        model_inputs[0] = command
        self._last_command = command
        self._send(self._policy, k, states, self.horizon)
        violations = self._violations(
            states, gathered.predicted, gathered.radii, self._last_robot_terms
        )
        step_time = time.perf_counter() - t_start
        return StepResult(
            command=command.copy(),
            plan_states=states.copy(),
            plan_inputs=model_inputs,
            status=drive.status,
            fallback=fallback,
            qp_iterations=drive.qp_iterations,
            sqp_iterations=drive.sqp_iterations,
            step_time=step_time,
            solver_time=drive.solver_time,
            solve_time=drive.solve_time,
            violations=violations,
            recovered=drive.recovered,
            message=self._sent,
            neighbours=gathered.neighbours.count,
            slack=slack,
            multipliers=multipliers,
            infeasible_qps=drive.infeasible_qps,
            phases=self._phases(step_time, drive.solver_time),
        )

    def _phases(self, step_time: float, solver_time: float) -> dict[str, float]:
        """The step's wall time (s) by phase: linearise (the terms), write (values into
        the QP), solve (inside the solver library), check (status and residual check, the
        back-end's own bookkeeping), rest (gather, start point, driver logic, commit)."""
        linearise, write, backend = self._clock
        return {
            "linearise": linearise,
            "write": write,
            "solve": solver_time,
            "check": max(backend - solver_time, 0.0),
            "rest": max(step_time - linearise - write - backend, 0.0),
        }

    def _class_duals(self, solution: QPSolution) -> tuple[dict, dict]:
        """Per constraint class: the summed slack (softened classes) and the largest
        multiplier |y| of its rows in ``solution`` (one gather per kind, fixed at setup)."""
        dual_names, dual_rows, dual_starts, slack_names, slack_vars, slack_starts = self._duals
        multipliers = slack = {}
        if dual_names:
            size = solution.y.take(dual_rows)
            np.absolute(size, out=size)
            largest = np.maximum.reduceat(size, dual_starts)
            multipliers = dict(zip(dual_names, largest.tolist(), strict=True))
        if slack_names:
            used = solution.x.take(slack_vars)
            np.maximum(used, _ZERO, out=used)
            summed = np.add.reduceat(used, slack_starts)
            slack = dict(zip(slack_names, summed.tolist(), strict=True))
        return slack, multipliers

    def subproblem(
        self,
        state: Sequence[float],
        obstacles: Sequence[Obstacle] = (),
        messages: Sequence[PlanMessage] = (),
        k: int | None = None,
    ) -> ConvexSubproblem:
        """The first convex subproblem ``step`` would solve now (for inspection and tests);
        ``state``, ``obstacles``, ``messages`` and ``k`` as in ``step``."""
        state = self._check_state(state)
        k = self._step_index(k)
        obstacles, messages = self._received(obstacles, messages)
        xbar, wbar = self.start_point(state)
        return self.convexify(state, xbar, wbar, gather(self, state, obstacles, messages, k))

    # -- the operations a driver uses (``drivers.Operations``) ---------------------------
    def convexify(
        self, state, xbar, wbar, gathered: StepInputs, trust_scale: float = 1.0
    ) -> ConvexSubproblem:
        """The convex subproblem linearised at (xbar (N+1, nx), wbar (N, nu))."""
        t0 = time.perf_counter()
        sub = self.linearise(
            state,
            xbar,
            wbar,
            gathered.slot_centres,
            gathered.slot_radii,
            gathered.neighbours,
            gathered.formation,
            trust_scale,
        )
        self._clock[_LINEARISE] += time.perf_counter() - t0
        return sub

    def linearise(
        self,
        state,
        xbar,
        wbar,
        centres,
        radii,
        neighbours: NeighbourPlans | None = None,
        formation=None,
        trust_scale: float = 1.0,
    ) -> ConvexSubproblem:
        """The convex subproblem around (``xbar`` (N+1, nx), ``wbar`` (N, nu) internal
        inputs), the terms' values written at that point.

        Parameters
        ----------
        state : (nx,) measured state
        xbar, wbar : the linearisation point
        centres, radii : (S, N, 2), (S,) the obstacles given a slot, predicted over the
            horizon (m)
        neighbours : the aligned plans of the neighbours given a slot, or None
        formation : the formation neighbours' ``FormationTargets``, or None
        trust_scale : factor on the trust region (trust-region driver)
        """
        direction = speed = fast = None
        if self.polar:
            floor = self.config.mpc.speed_floor
            direction, speed = velocity_directions(wbar, xbar[:-1, 2], self._last_command[1], floor)
            fast = speed > floor  # else the direction is held (a crawl)
        point = LinearisationPoint(
            state=state,
            xbar=xbar,
            wbar=wbar,
            last_command=self._last_command,
            goal=self.goal,
            centres=centres,
            radii=radii,
            neighbours=neighbours,
            formation=formation,
            trust_scale=trust_scale,
            direction=direction,
            speed=speed,
            fast=fast,
        )
        sub = assemble(self.terms, point)
        self._last_robot_terms = sub.halfplanes.get("robot", self._last_robot_terms)
        return sub

    def solve_subproblem(self, sub: ConvexSubproblem, state, warm) -> QPSolution:
        """Write ``sub`` into the QP and solve it from ``warm``; a back-end that raises
        gives a failed solve (``SolveStatus.SOLVER_ERROR``), not a crashed loop."""
        t0 = time.perf_counter()
        try:
            self.qp.write(sub)
            t1 = time.perf_counter()
            self._clock[_WRITE] += t1 - t0
            result = self._solve(state, warm)
            self._clock[_BACKEND] += time.perf_counter() - t1
            return result
        except Exception:
            qp = self.qp
            return QPSolution(
                status=SolveStatus.SOLVER_ERROR,
                x=np.zeros(qp.n),
                y=np.zeros(qp.m),
                iterations=0,
                solver_time=time.perf_counter() - t0,
                solve_time=0.0,
                primal_residual=np.inf,
            )

    def iterate(self, result: QPSolution) -> tuple[np.ndarray, np.ndarray]:
        """(states (N+1, nx), internal inputs (N, nu)) of a QP solution."""
        qp = self.qp
        X = result.x[qp.state_slice].reshape(-1, self.nx)
        W = result.x[qp.input_slice].reshape(-1, self.nu)
        return X, W

    def merit(self, X, W, gathered: StepInputs, sub: ConvexSubproblem) -> float:
        """True cost of a plan plus the QP's slack prices on its true violations."""
        return truth.merit(
            self.config,
            self.goal,
            X,
            self._model_inputs(X, W),
            self._last_command,
            gathered.slot_centres,
            gathered.slot_radii,
            sub.halfplanes.get("robot"),
            gathered.formation,
        )

    def start_point(self, state: np.ndarray, hold: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Previous plan shifted one step and started at ``state``; hold still if none."""
        N = self.horizon
        if self._states is None or hold:
            return np.tile(state, (N + 1, 1)), np.zeros((N, self.nu))
        return _shifted(self._states, state), _shifted(self._inputs)

    def warm_start(self, xbar, wbar, cold: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """(x, y) for the solver: the last solution shifted one stage (or zeros, cold),
        with the linearisation point's states and inputs."""
        qp = self.qp
        if self._warm is None or cold:
            x, y = np.zeros(qp.n), None
        else:
            x = self._warm[0][qp.primal_shift]
            y = self._warm[1][qp.dual_shift]
        x[qp.state_slice] = xbar.ravel()
        x[qp.input_slice] = wbar.ravel()
        return x, y

    def flown(
        self, state: np.ndarray, w: np.ndarray, reroll: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """(states, inputs) of the plan the robot would fly with internal inputs w from
        ``state``: w clipped to the bounds, then rolled out."""
        inputs, states = self.clip(w, self._rollout(state, w), reroll)
        return states, inputs

    def clip(
        self, w: np.ndarray, states: np.ndarray, reroll: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """Inputs within their bounds and the speed disk, and the states they give.

        OSQP is only accurate to its tolerance, and the circumscribed speed polygon lets
        the plan exceed v_max slightly off its facet centres: with ``reroll``, where
        clipping changes an input, the states are rolled out again (the internal model is
        linear: a cumulative sum).
        """
        clipped = np.minimum(np.maximum(w, self._lo), self._hi)  # np.clip, without its overhead
        if self.polar:
            v_max = self._v_max
            speed = np.hypot(clipped[:, 0], clipped[:, 1])
            # speed.max() (NaN first) without its overhead; at most v_max: every scale
            # below would be exactly 1
            if speed[speed.argmax()] > v_max:
                scale = np.minimum(_ONE, v_max / np.maximum(speed, _TINY_SPEED))
                clipped[:, :2] *= scale[:, None]
        if not reroll or np.array_equal(clipped, w):
            return clipped, states
        return clipped, self._rollout(states[0], clipped)

    # -- pieces of the step ----------------------------------------------------------------
    def _model_inputs(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """Internal inputs (N, nu) -> the model's inputs, [v, phi, omega] for the polar robot."""
        if not self.polar:
            return inputs.copy()
        return to_polar(states[:-1, 2], inputs, phi_at_rest=self._last_command[1])

    def _solve(self, state: np.ndarray, warm):
        """The QP as written, by the back-end, in world coordinates or (``solver.origin =
        "robot"``) in coordinates centred on the measured position.

        OSQP stops once its residuals are within eps_abs + eps_rel times the size of the
        data, and in world coordinates that size grows with the distance of the robot,
        its neighbours and obstacles from the origin: once the largest finite bound
        exceeds ``(residual_tolerance - eps_abs) / eps_rel`` (9 m at the defaults) a QP
        OSQP calls solved can fail our residual check for no other reason; and a robot
        more than ``max_abs_value`` (1e5 m) from the origin (map coordinates such as UTM)
        has a solution our check rejects as huge. Then a world-coordinate solve that fails
        the check (``RESIDUAL_CHECK_FAILED``, or ``NUMERICAL_ERROR``: huge or non-finite)
        is solved once more centred on the robot (the same QP); its times and iterations
        are added to the first's. Under ``solver.time_limit`` each of the two solves has
        that limit (with ``"osqp+piqp"`` its OSQP part: a PIQP solve after it is not
        limited).
        """
        qp = self.qp
        if not self._robot_origin:
            result = self.backend.solve(warm[0], warm[1], hessian_changed=qp.has_gauss_newton)
            if self._check_answers:
                result = self._accepted(result)
            if result.status not in _CENTRED_AGAIN or qp.data_size() <= self._centred_beyond:
                return result
            self.centred_retries += 1
            again = self._solve_centred(state, warm)
            return replace(
                again,
                iterations=result.iterations + again.iterations,
                solver_time=result.solver_time + again.solver_time,
                solve_time=result.solve_time + again.solve_time,
            )
        return self._solve_centred(state, warm)

    def _solve_centred(self, state: np.ndarray, warm) -> QPSolution:
        """The QP as written, solved in coordinates centred on the measured position."""
        qp = self.qp
        offset = qp.origin_offset(state[:2])
        with qp.shifted(offset):
            result = self.backend.solve(
                warm[0] - offset, warm[1], hessian_changed=qp.has_gauss_newton
            )
            if self._check_answers:
                result = self._accepted(result)
        return replace(result, x=result.x + offset)

    def _accepted(self, result) -> QPSolution:
        """A custom back-end's answer through our own acceptance check
        (``osqp_backend.check_solution``, in the coordinates of the QP as written now): a
        primal or dual vector of the wrong shape, a non-finite or huge entry or a large
        residual is a failed solve whatever status it reports; an unknown status is
        ``UNSOLVED``. An answer that is not a ``QPSolution`` raises (a solver error)."""
        qp = self.qp
        status = result.status if isinstance(result.status, SolveStatus) else SolveStatus.UNSOLVED
        x = np.asarray(result.x, dtype=float) if result.x is not None else None
        if x is None or x.shape != (qp.n,):
            x = np.full(qp.n, np.nan)
        y = np.asarray(result.y, dtype=float) if result.y is not None else np.zeros(qp.m)
        if y.shape != (qp.m,):
            y = np.full(qp.m, np.nan)
        return check_solution(
            qp,
            self.config.solver,
            x,
            y,
            status,
            int(result.iterations),
            float(result.solver_time),
            float(result.solve_time),
        )

    def _rollout(self, state: np.ndarray, w: np.ndarray) -> np.ndarray:
        """States (N+1, nx) of internal inputs w (N, nu) flown from ``state`` (the internal
        model is linear: q_{n+1} = q_n + dt w_n)."""
        states = np.empty((w.shape[0] + 1, self.nx))
        states[0] = state
        states[1:] = state + self.config.mpc.dt * np.cumsum(w, axis=0)
        return states

    def _fallback_plan(self, state) -> tuple[str, np.ndarray, np.ndarray]:
        """Previous plan shifted one step, its tail braking; braking when none is left
        (``ControllerBase._braking_plan``)."""
        return self._braking_plan(state, self._inputs)


__all__ = ["SQPController"]

"""One robot's convexified sequential-QP MPC.

A control step, top to bottom (``SQPController.step``):

1. the linearisation point is the previous plan shifted one step, starting at the measured
   state (a robot at rest has its velocity direction pointed at the goal, see below);
2. ``linearize`` turns dynamics, obstacle circles and (later) robot and formation terms into
   affine pieces, which are written into the QP whose structure was fixed at setup;
3. OSQP is updated with values only and warm-started from the previous solution shifted;
4. the status and our own residual check decide whether the solution is used; otherwise the
   documented fallback (previous plan shifted, then braking) gives the command;
5. the command u_0 and the new plan are returned.

Singularity at rest. The polar model (eq. 4.5) loses the phi column of its Jacobian at
v = 0, so a QP linearised at rest cannot see that the velocity direction matters and a
robot whose goal is beside or behind it would stall. Two measures, both only where the
linearisation speed is below ``MPCConfig.speed_floor``: the linearisation input's phi is
set to the bearing of the goal (so the v column points at the goal), and the phi and theta
sensitivities are evaluated at the floor speed. At rest phi has no meaning, so the
effort term's reference phi (Delta u_0) is taken from the linearisation point too.
"""

import time
from collections.abc import Sequence

import numpy as np

from linearize import PolarKinematics, SingleIntegrator, circle_halfplanes, linearize_dynamics
from linearize.angles import wrap_angle
from sqp_formation.config import ControllerConfig
from sqp_formation.errors import DimensionError
from sqp_formation.mpc_qp import MPCQuadraticProgram
from sqp_formation.obstacles import Obstacle, obstacle_arrays, predict_centres
from sqp_formation.osqp_backend import OSQPBackend
from sqp_formation.results import StepResult
from sqp_formation.status import SolveStatus
from sqp_formation.subproblem import ConvexSubproblem, HalfPlaneTerms


def make_model(config: ControllerConfig):
    """The discrete model named by ``config.mpc.model``."""
    if config.mpc.model == "polar":
        return PolarKinematics(dt=config.mpc.dt)
    return SingleIntegrator(dt=config.mpc.dt)


def input_bounds(config: ControllerConfig, nu: int) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper input bounds (nu,) (eq. 4.8d)."""
    mpc = config.mpc
    if nu == 3:
        return (
            np.array([0.0, -mpc.phi_max, -mpc.omega_max]),
            np.array([mpc.v_max, mpc.phi_max, mpc.omega_max]),
        )
    return np.full(2, -mpc.v_max), np.full(2, mpc.v_max)


class SQPController:
    """Convexified MPC for one robot (thesis eq. 4.10, linearised each step).

    Parameters
    ----------
    config : ControllerConfig, fixed for the controller's life
    goal : (nx,) goal state q_goal
    backend : optional QP back-end factory ``f(qp, solver_config)``; OSQP by default
    """

    def __init__(self, config: ControllerConfig, goal: Sequence[float], backend=None):
        self.config = config
        self.model = make_model(config)
        self.nx, self.nu = self.model.nx, self.model.nu
        self.horizon = config.mpc.horizon
        self.qp = MPCQuadraticProgram(config, self.nx, self.nu, {"obstacle": config.max_obstacles})
        self.backend = (backend or OSQPBackend)(self.qp, config.solver)
        lo, hi = input_bounds(config, self.nu)
        self.u_min, self.u_max = lo, hi
        self._lo = np.tile(lo, (self.horizon, 1))
        self._hi = np.tile(hi, (self.horizon, 1))
        trust = np.full(self.nu, np.inf)
        if config.sqp.mode == "converged":
            trust = config.sqp.trust_region * (hi - lo)
        if self.nu == 3:
            trust[1] = min(trust[1], config.sqp.phi_trust_region)
        self._trust = trust
        self._times = config.mpc.dt * np.arange(1, self.horizon + 1)
        self._keep_out = config.robot.safety_radius
        self.set_goal(goal)
        self.reset()

    # -- state -----------------------------------------------------------------------
    def set_goal(self, goal: Sequence[float]) -> None:
        """Change the goal state (nx,)."""
        goal = np.asarray(goal, dtype=float)
        if goal.shape != (self.nx,) or not np.all(np.isfinite(goal)):
            raise DimensionError(f"goal: expected {self.nx} finite numbers, got {goal!r}")
        self.goal = goal

    def reset(self) -> None:
        """Forget the plan, the warm start and the last applied input."""
        self._plan_states: np.ndarray | None = None
        self._plan_inputs: np.ndarray | None = None
        self._warm: tuple[np.ndarray, np.ndarray] | None = None
        self._last_input = np.zeros(self.nu)

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The current plan (states (N+1, nx), inputs (N, nu)), or None before a step."""
        if self._plan_states is None:
            return None
        return self._plan_states, self._plan_inputs

    # -- the control step ----------------------------------------------------------------
    def step(self, state: Sequence[float], obstacles: Sequence[Obstacle] = ()) -> StepResult:
        """Compute the command for the measured ``state`` (nx,).

        ``obstacles`` are as seen now; moving ones are predicted at constant velocity.
        """
        t_start = time.perf_counter()
        state = np.asarray(state, dtype=float)
        if state.shape != (self.nx,) or not np.all(np.isfinite(state)):
            raise DimensionError(f"state: expected {self.nx} finite numbers, got {state!r}")
        qp = self.qp
        xbar, ubar = self._linearisation_point(state)
        centres, velocities, radii = obstacle_arrays(obstacles)
        predicted = predict_centres(centres, velocities, self._times)  # (K, N, 2)
        slots = self._nearest(state, centres, radii)

        warm = self._warm_start(xbar, ubar)
        solution, iterations, sqp_iterations = None, 0, 0
        solver_time = solve_time = 0.0
        status = SolveStatus.UNSOLVED
        for _ in range(self.config.sqp.iterations):
            qp.write(self.linearise(state, xbar, ubar, predicted[slots], radii[slots]))
            result = self.backend.solve(warm[0], warm[1], hessian_changed=False)
            sqp_iterations += 1
            iterations += result.iterations
            solver_time += result.solver_time
            solve_time += result.solve_time
            status = result.status
            if not status.usable:
                break
            solution = result
            X, U = result.x[qp.states], result.x[qp.inputs]
            change = max(float(np.max(np.abs(U - ubar))), float(np.max(np.abs(X - xbar))))
            xbar, ubar = X, U
            warm = (result.x, result.y)
            if change < self.config.sqp.tolerance:
                break

        if solution is not None:
            fallback = None
            states, inputs = xbar.copy(), ubar.copy()
            self._warm = (solution.x, solution.y)
            status = solution.status if status.usable else status
        else:
            fallback, states, inputs = self._fallback_plan(state)
            self._warm = None
        command = self._safe_command(inputs[0])
        inputs[0] = command
        self._plan_states, self._plan_inputs = states, inputs
        self._last_input = command
        violations = self._violations(states, predicted, radii)
        return StepResult(
            command=command.copy(),
            plan_states=states.copy(),
            plan_inputs=inputs.copy(),
            status=status,
            fallback=fallback,
            qp_iterations=iterations,
            sqp_iterations=sqp_iterations,
            step_time=time.perf_counter() - t_start,
            solver_time=solver_time,
            solve_time=solve_time,
            violations=violations,
        )

    def subproblem(self, state: Sequence[float], obstacles: Sequence[Obstacle] = ()):
        """The first convex subproblem ``step`` would solve now (for inspection and tests)."""
        state = np.asarray(state, dtype=float)
        xbar, ubar = self._linearisation_point(state)
        centres, velocities, radii = obstacle_arrays(obstacles)
        slots = self._nearest(state, centres, radii)
        predicted = predict_centres(centres[slots], velocities[slots], self._times)
        return self.linearise(state, xbar, ubar, predicted, radii[slots])

    # -- pieces of the step ----------------------------------------------------------------
    def _linearisation_point(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Previous plan shifted one step and started at ``state``; hold still if none."""
        N = self.horizon
        if self._plan_states is None:
            xbar = np.tile(state, (N + 1, 1))
            ubar = np.zeros((N, self.nu))
        else:
            xbar = np.concatenate([self._plan_states[1:], self._plan_states[-1:]])
            ubar = np.concatenate([self._plan_inputs[1:], self._plan_inputs[-1:]])
            xbar[0] = state
        if self.nx == 3 and self.config.mpc.speed_floor > 0.0:
            slow = ubar[:, 0] < self.config.mpc.speed_floor
            to_goal = self.goal[:2] - xbar[:-1, :2]
            far = np.hypot(to_goal[:, 0], to_goal[:, 1]) > 1e-3
            aim = slow & far
            if np.any(aim):
                bearing = np.arctan2(to_goal[:, 1], to_goal[:, 0]) - xbar[:-1, 2]
                phi = np.clip(
                    wrap_angle(bearing), -self.config.mpc.phi_max, self.config.mpc.phi_max
                )
                ubar[aim, 1] = phi[aim]
        return xbar, ubar

    def _warm_start(
        self, xbar: np.ndarray, ubar: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        qp = self.qp
        if self._warm is None:
            x, y = np.zeros(qp.n), None
        else:
            x = self._warm[0][qp.primal_shift]
            y = self._warm[1][qp.dual_shift]
        x[qp.states] = xbar
        x[qp.inputs] = ubar
        return x, y

    def linearise(self, state, xbar, ubar, centres, radii) -> ConvexSubproblem:
        """The convex subproblem around (xbar (N+1, nx), ubar (N, nu)).

        ``centres`` (S, N, 2) and ``radii`` (S,) are the obstacles given a slot, predicted
        over the horizon.
        """
        mpc, N = self.config.mpc, self.horizon
        dynamics = linearize_dynamics(self.model, xbar[:-1], ubar, mpc.speed_floor)
        heading = None
        reference = self._last_input.copy()
        if self.nx == 3:
            # eq. 4.6 with the heading error wrapped to (-pi, pi]
            heading = xbar[:, 2] - wrap_angle(xbar[:, 2] - self.goal[2])
            if reference[0] < mpc.speed_floor:  # at rest phi is undefined (module docstring)
                reference[1] = ubar[0, 1]
        lower = np.minimum(np.maximum(self._lo, ubar - self._trust), self._hi)
        upper = np.maximum(np.minimum(self._hi, ubar + self._trust), lower)
        halfplanes = {}
        S = self.config.max_obstacles
        if S:
            normal = np.zeros((S, N, 2))
            offset = np.zeros((S, N))
            active = np.zeros((S, N), dtype=bool)
            k = centres.shape[0]
            if k:
                hp = circle_halfplanes(
                    xbar[None, 1:, :2], centres, (radii + self._keep_out)[:, None]
                )
                normal[:k], offset[:k], active[:k] = hp.normal, hp.offset, True
            halfplanes["obstacle"] = HalfPlaneTerms(normal, offset, active)
        return ConvexSubproblem(
            state0=state,
            dynamics=dynamics,
            input_lower=lower,
            input_upper=upper,
            goal=self.goal,
            heading_targets=heading,
            effort_reference=reference,
            halfplanes=halfplanes,
        )

    def _nearest(self, state, centres, radii) -> np.ndarray:
        """Indices of the obstacles that get a slot: all, or the nearest ``max_obstacles``."""
        S = self.config.max_obstacles
        if centres.shape[0] <= S:
            return np.arange(centres.shape[0])
        gap = np.hypot(*(centres - state[:2]).T) - radii
        return np.sort(np.argpartition(gap, S - 1)[:S])

    def _fallback_plan(self, state) -> tuple[str, np.ndarray, np.ndarray]:
        """Previous plan shifted one step, its tail braking; braking when none is left."""
        brake = np.zeros(self.nu)
        if self.nu == 3:
            brake[1] = self._last_input[1]
        if self._plan_inputs is None:
            return "brake", np.tile(state, (self.horizon + 1, 1)), np.tile(brake, (self.horizon, 1))
        inputs = np.concatenate([self._plan_inputs[1:], brake[None]])
        if self.nu == 3:
            stale = inputs[0, 0] == 0.0 and np.all(inputs[:, 0] == 0.0)
        else:
            stale = not np.any(inputs)
        # re-predict from the measured state with the true model so the plan stays honest
        states = np.empty((self.horizon + 1, self.nx))
        states[0] = state
        for n in range(self.horizon):
            states[n + 1] = self.model.step(states[n], inputs[n])
        return ("brake" if stale else "shifted_plan"), states, inputs

    def _safe_command(self, u: np.ndarray) -> np.ndarray:
        """Clip to the input bounds; a non-finite command becomes braking."""
        if not np.all(np.isfinite(u)):
            u = np.zeros(self.nu)
        return np.clip(u, self.u_min, self.u_max)

    def _violations(self, states, predicted, radii) -> dict[str, float]:
        """Largest violation (m) of the true constraints by the plan, per class."""
        out = {"obstacle": 0.0, "map": 0.0}
        pos = states[1:, :2]
        if radii.size:
            dist = np.linalg.norm(pos[None] - predicted, axis=-1)
            out["obstacle"] = float(max(0.0, np.max(radii[:, None] + self._keep_out - dist)))
        if self.config.mpc.map_bounds is not None:
            (xmin, xmax), (ymin, ymax) = self.config.mpc.map_bounds
            lo, hi = np.array([xmin, ymin]), np.array([xmax, ymax])
            out["map"] = float(max(0.0, np.max(lo - pos), np.max(pos - hi)))
        return out

"""One robot's convexified sequential-QP MPC.

A control step, top to bottom (``SQPController.step``):

1. the measured state and the neighbours' messages come in; the messages are aligned to
   my prediction times (``_received``: ``neighbours.gather_neighbours`` and the formation
   neighbours' plans);
2. the linearisation point is the previous plan shifted one step, starting at the measured
   state;
3. ``linearize`` turns the nonlinear pieces — obstacle circles, robot half-planes, the
   speed disk, the polar input costs and the formation cost — into affine or quadratic
   pieces (``linearise``), written into the QP whose structure was fixed at setup;
4. OSQP is updated with values only and warm-started from the previous solution shifted
   (with ``SolverConfig.refine_eps_rel`` set, a QP it calls solved at its first
   termination check goes on to a tighter tolerance: there the warm start passed a test
   too loose to mean anything);
5. the status and our own residual check decide whether the solution is used; otherwise the
   documented fallback (previous plan shifted, then braking) gives the command;
6. the command u_0 goes out, and my own plan is packed into the message I share.

The singularity at rest. In the thesis's inputs [v, phi, omega] the model (eq. 4.5) loses
the phi column of its Jacobian at v = 0, so a QP linearised at rest cannot see that the
velocity direction matters and a robot whose goal is beside or behind it would stall.
Internally the controller therefore uses the world-frame velocity w = [a, b, omega]
(``linearize.parametrisation``), in which eq. 4.5 is linear and has no singularity. The
thesis's costs on phi, Delta v and Delta phi become Gauss–Newton terms; where the
linearisation speed is below ``MPCConfig.speed_floor`` the direction of motion is undefined
and the previous step's phi, relative to the heading, is kept (a robot that stops keeps its
phi while it may turn; at rest phi = the last command's), and direction changes are scaled
by the floor speed instead of 1/v. Commands and plans are reported in the thesis's inputs.

In ``sqp.mode = "converged"`` the QPs form a trust-region SQP on the true merit (the
nonlinear cost plus the QP's own slack penalties on the true violations): a step that does
not lower it below the best plan so far — the linearisation point itself, flown from the
measured state, to begin with — is rejected and the trust region halved. Its QPs also keep
e . w >= 0 at the stages linearised at a crawl behind a faster one, the linearisation of
v >= 0 (eq. 4.8d) along the held direction e: the Gauss–Newton terms see a velocity
reversed along e only as a negative linearised speed, cheap, while in the thesis's inputs
it is phi turned by pi, which R_eff's Delta phi weight (20) makes dear; without the row,
plans arriving at a crawl reversed their tails and the SQP stalled up to +221 % above the
reference's cost. Where the linearisation point itself reverses, the row's bound is its
own e . w, so that it stays feasible inside any trust region. (The row used to hold at
every stage: that made such QPs infeasible once the trust region had shrunk, and held
a pentagon robot 31 % above the reference, ``compare pentagon --set formation.damping=0
--set sqp.crawl_cone=true``, step 42.) ``sqp.crawl_cone`` gives the real-time iteration
the same protection.
"""

import time
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from linearize import (
    GaussNewtonGroups,
    GaussNewtonTerms,
    WorldVelocityKinematics,
    circle_halfplanes,
    linearize_dynamics,
    polar_input_factors,
    speed_polygon,
    to_polar,
    velocity_directions,
)
from linearize.angles import wrap_array
from linearize.formation import distance_terms, heading_terms
from sqp_formation.config import ControllerConfig
from sqp_formation.controller_base import ControllerBase
from sqp_formation.messages import PlanMessage, align_many, make_message
from sqp_formation.model import input_bounds, make_model
from sqp_formation.mpc_qp import MPCQuadraticProgram
from sqp_formation.neighbours import (
    NeighbourPlans,
    no_robot_terms,
    robot_halfplanes,
)
from sqp_formation.obstacles import Obstacle, obstacle_arrays, predict_centres
from sqp_formation.osqp_backend import OSQPBackend
from sqp_formation.results import StepResult
from sqp_formation.status import SolveStatus
from sqp_formation.subproblem import ConvexSubproblem, HalfPlaneTerms

# 0-d float64 constants: numpy converts a Python float operand on every call, these it does not
_ONE = np.array(1.0)
_TINY_SPEED = np.array(1e-12)


class SQPController(ControllerBase):
    """Convexified MPC for one robot (thesis eq. 4.10, linearised each step).

    Parameters
    ----------
    config : ControllerConfig, fixed for the controller's life
    goal : (nx,) goal state q_goal
    robot_id : this robot's id in the messages it sends
    backend : optional QP back-end factory ``f(qp, solver_config)``; OSQP by default

    Attributes
    ----------
    model : the true model (``PolarKinematics`` or ``SingleIntegrator``)
    u_min, u_max : (nu,) bounds of the model's inputs; every command lies within them
    """

    def __init__(
        self, config: ControllerConfig, goal: Sequence[float], robot_id: int = 0, backend=None
    ):
        self.config = config
        self.robot_id = int(robot_id)
        mpc = config.mpc
        self.model = make_model(config)
        self.polar = mpc.model == "polar"
        self.internal = WorldVelocityKinematics(mpc.dt) if self.polar else self.model
        self.nx, self.nu = self.model.nx, self.model.nu
        self.horizon = N = mpc.horizon
        self.qp = MPCQuadraticProgram(
            config,
            self.nx,
            self.nu,
            {"obstacle": config.max_obstacles, "robot": config.avoidance.slots},
            polar=self.polar,
            formation_slots=config.formation.max_neighbours,
            formation_band=config.formation.band is not None,
        )
        if backend is None and config.solver.backend != "osqp":
            from sqp_formation.qpsolvers_backend import QpsolversBackend

            self.backend = QpsolversBackend(self.qp, config.solver, config.solver.backend)
        else:
            self.backend = (backend or OSQPBackend)(self.qp, config.solver)
        self.u_min, self.u_max = input_bounds(config, self.nu)
        # bounds of the internal inputs: a, b within the speed disk's box, omega
        lo = -np.full(self.nu, mpc.v_max)
        if self.polar:
            lo[2] = -mpc.omega_max
        self._lo, self._hi = np.tile(lo, (N, 1)), np.tile(-lo, (N, 1))
        trust = np.full(self.nu, np.inf)
        if config.sqp.mode == "converged":
            trust = config.sqp.trust_region * 2.0 * -lo
        self._trust = trust
        self._bounded_steps = bool(np.isfinite(trust).any())
        self._converged_mode = config.sqp.mode == "converged"
        self._trust_scale = 1.0
        # which obstacle slots are used, by the number of obstacles given one (read-only)
        self._obstacle_active = []
        for used in range(config.max_obstacles + 1):
            active = np.zeros((config.max_obstacles, N), dtype=bool)
            active[:used] = True
            active.setflags(write=False)
            self._obstacle_active.append(active)
        # configuration constants read every step (some are properties that build objects)
        self._policy = config.avoidance.policy
        self._budget = config.sqp.iterations
        self._robot_slots = config.avoidance.slots
        self._map_box = None
        if mpc.map_bounds is not None:
            (xmin, xmax), (ymin, ymax) = mpc.map_bounds
            self._map_box = (np.array([xmin, ymin]), np.array([xmax, ymax]))
        self._times = mpc.dt * np.arange(1, N + 1)
        self._v_max = mpc.v_max
        self._robot_origin = config.solver.origin == "robot"
        self._hold_check = config.sqp.hold_check and self.polar and not self._converged_mode
        self.hold_restarts = 0  # steps linearised around holding still by the hold check
        # the rest damping's Jacobian (2N, 1) of ones, when the QP has its group
        self._rest_ones = None
        if "rest_prox" in self.qp.gauss_newton_vars:
            self._rest_ones = np.ones((2 * N, 1))
            self._rest_ones.setflags(write=False)
        self._keep_out = config.robot.safety_radius
        # the internal model is linear: its affine form never changes
        self._dynamics = linearize_dynamics(
            self.internal, np.zeros((N, self.nx)), np.zeros((N, self.nu))
        )
        self.set_goal(goal)
        self.reset()

    # -- state -----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the plan, the warm start and the last applied input."""
        self._states: np.ndarray | None = None  # (N+1, nx)
        self._inputs: np.ndarray | None = None  # (N, nu), internal parametrisation
        self._warm: tuple[np.ndarray, np.ndarray] | None = None
        self._last_command = np.zeros(self.nu)
        self._sent: PlanMessage | None = None
        self._last_robot_terms: HalfPlaneTerms | None = None
        self._k = 0
        self._formation: dict[int, float] = {}

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The current plan: states (N+1, nx) and the model's inputs (N, nu), or None."""
        if self._states is None:
            return None
        return self._states, self._model_inputs(self._states, self._inputs)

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
        state = self._check_state(state)
        k = self._k if k is None else int(k)
        qp = self.qp
        xbar, wbar = self._linearisation_point(state)
        predicted, radii, slots, neighbours, formation = self._received(
            state, obstacles, messages, k
        )
        warm = self._warm_start(xbar, wbar)
        solution, iterations, sqp_iterations = None, 0, 0
        solver_time = solve_time = 0.0
        status = SolveStatus.UNSOLVED
        recovered = False
        merit = np.inf
        self._trust_scale = 1.0
        budget = self._budget
        if slots.size == radii.size:  # every obstacle has a slot (slots is 0..K-1)
            centres, slot_radii = predicted, radii
        else:
            centres, slot_radii = predicted[slots], radii[slots]
        start = last_usable = None  # converged mode: the plan every iterate must beat
        pending = None  # a subproblem already linearised around (xbar, wbar)
        if self._hold_check and self._erratic(wbar):
            pending = self.linearise(state, xbar, wbar, centres, slot_radii, neighbours, formation)
            X0, W0 = self._flown(state, wbar)
            xh, wh = self._linearisation_point(state, hold=True)
            shifted = self._merit(X0, W0, centres, slot_radii, pending, formation)
            if self._merit(xh, wh, centres, slot_radii, pending, formation) < shifted:
                xbar, wbar = xh, wh  # holding still beats the shifted plan: start from there
                warm = self._warm_start(xbar, wbar, cold=True)
                pending = None
                self.hold_restarts += 1
        while sqp_iterations < budget:
            if pending is None:
                sub = self.linearise(state, xbar, wbar, centres, slot_radii, neighbours, formation)
            else:
                sub, pending = pending, None
            if self._converged_mode and start is None:
                # the linearisation point itself, flown from the measured state, is a plan
                # too: an iterate is accepted only if it lowers the merit below it (the QP's
                # model is blind to some true costs, e.g. reversing at a crawl flips phi by
                # pi in the polar model but changes e . w only, and its solution can be
                # worse than where it started)
                start = self._flown(state, wbar)
                merit = self._merit(*start, centres, slot_radii, sub, formation)
            qp.write(sub)
            result = self._solve(state, warm)
            sqp_iterations += 1
            iterations += result.iterations
            solver_time += result.solver_time
            solve_time += result.solve_time
            status = result.status
            if not status.usable:
                if last_usable is None and not recovered and self._states is not None:
                    # recovery: the shifted plan may sit where its own linearisation is
                    # infeasible (e.g. inside a gap another robot claims); linearise once
                    # more around holding still at the measured state, from a cold start
                    # (converged mode: holding still is then the plan to beat)
                    recovered, budget = True, budget + 1
                    xbar, wbar = self._linearisation_point(state, hold=True)
                    warm = self._warm_start(xbar, wbar, cold=True)
                    start, merit = None, np.inf
                    continue
                break
            X = result.x[qp.state_slice].reshape(-1, self.nx)
            W = result.x[qp.input_slice].reshape(-1, self.nu)
            if self._converged_mode:
                # trust-region SQP on the true merit: a step that does not lower it is
                # rejected and the trust region halved; an accepted one widens it again.
                # The merit is that of the plan the robot would fly: the circumscribed
                # speed polygon lets an iterate exceed v_max between its tangent points,
                # and scoring the unclipped iterate accepted infeasible, too cheap plans
                # that then blocked every later step (2 % above the reference on swap4).
                W, X = self._clip_internal(W, X)
                value = self._merit(X, W, centres, slot_radii, sub, formation)
                last_usable = result
                # a tie is accepted: at a fixed point the QP returns the plan it started
                # from, and rejecting that would halve the trust region ten times
                if value > merit + 1e-9 * max(1.0, abs(merit)):
                    self._trust_scale *= 0.5
                    if self._trust_scale < 1e-3:
                        break
                    continue
                merit = min(merit, value)
                self._trust_scale = min(1.0, 2.0 * self._trust_scale)
            solution = result
            if sqp_iterations >= budget:  # the last QP allowed: no convergence test needed
                xbar, wbar = X, W
                break
            change = max(float(np.max(np.abs(W - wbar))), float(np.max(np.abs(X - xbar))))
            xbar, wbar = X, W
            warm = (result.x, result.y)
            if change < self.config.sqp.tolerance:
                break

        if solution is None and last_usable is not None:
            # converged mode, no iterate beat the linearisation point: fly that plan
            solution = last_usable
            xbar, wbar = start
        if solution is not None:
            fallback = None
            inputs, states = self._clip_internal(wbar, xbar.copy())
            self._warm = (solution.x, solution.y)
            status = solution.status
        else:
            fallback, states, inputs = self._fallback_plan(state)
            self._warm = None
        self._states, self._inputs = states, inputs
        model_inputs = self._model_inputs(states, inputs)
        command = self._safe_command(model_inputs[0])
        model_inputs[0] = command
        self._last_command = command
        mpc = self.config.mpc
        self._sent = make_message(self._policy, self.robot_id, k, k * mpc.dt, states, self.horizon)
        self._k = k + 1
        violations = self._violations(states, predicted, radii)
        violations["robot"] = self._robot_violation(states)
        return StepResult(
            command=command.copy(),
            plan_states=states.copy(),
            plan_inputs=model_inputs,
            status=status,
            fallback=fallback,
            qp_iterations=iterations,
            sqp_iterations=sqp_iterations,
            step_time=time.perf_counter() - t_start,
            solver_time=solver_time,
            solve_time=solve_time,
            violations=violations,
            recovered=recovered and solution is not None,
            message=self._sent,
            neighbours=neighbours.count,
        )

    def subproblem(
        self,
        state: Sequence[float],
        obstacles: Sequence[Obstacle] = (),
        messages: Sequence[PlanMessage] = (),
        k: int | None = None,
    ) -> ConvexSubproblem:
        """The first convex subproblem ``step`` would solve now (for inspection and tests)."""
        state = self._check_state(state)
        k = self._k if k is None else int(k)
        xbar, wbar = self._linearisation_point(state)
        predicted, radii, slots, neighbours, formation = self._received(
            state, obstacles, messages, k
        )
        return self.linearise(
            state, xbar, wbar, predicted[slots], radii[slots], neighbours, formation
        )

    def _received(self, state, obstacles, messages, k):
        """What the world and the neighbours gave this step, ready for ``linearise``.

        Returns the obstacles' predicted centres (K, N, 2) and radii (K,), the indices of
        those given a slot, the neighbours' aligned plans and the formation neighbours'.
        """
        centres, velocities, radii = obstacle_arrays(obstacles)
        predicted = predict_centres(centres, velocities, self._times)  # (K, N, 2)
        slots = self._nearest(state, centres, radii)
        neighbours = self._neighbours(state, messages, k)
        return predicted, radii, slots, neighbours, self._formation_plans(messages, k)

    def linearise(
        self,
        state,
        xbar,
        wbar,
        centres,
        radii,
        neighbours: NeighbourPlans | None = None,
        formation=None,
    ) -> ConvexSubproblem:
        """The convex subproblem around (xbar (N+1, nx), wbar (N, nu) internal inputs).

        ``centres`` (S, N, 2) and ``radii`` (S,) are the obstacles given a slot, predicted
        over the horizon; ``neighbours`` the aligned plans of the neighbours given a slot.
        """
        mpc, N = self.config.mpc, self.horizon
        reference = self._last_internal_reference(state)
        if self._bounded_steps:
            trust = self._trust * self._trust_scale
            lower = np.minimum(np.maximum(self._lo, wbar - trust), self._hi)
            upper = np.maximum(np.minimum(self._hi, wbar + trust), lower)
        else:  # real-time iteration: the plain bounds, the same arrays every step
            lower, upper = self._lo, self._hi
        heading = normals = cone = forward = None
        terms = {}
        if self.polar:
            # eq. 4.6 with the heading error wrapped to (-pi, pi]
            heading = xbar[:, 2] - wrap_array(xbar[:, 2] - self.goal[2])
            direction, speed_lin = velocity_directions(
                wbar, xbar[:-1, 2], self._last_command[1], mpc.speed_floor
            )
            last_v, last_phi = self._last_command[0], self._last_command[1]
            polar_terms = polar_input_factors(
                wbar,
                xbar[:-1, 2],
                direction,
                speed_lin,
                last_speed=last_v,
                last_phi=last_phi if last_v >= mpc.speed_floor else None,
                phi_weight=mpc.input_weight[1],
                dv_weight=mpc.effort_weight[0],
                dphi_weight=mpc.effort_weight[1],
            )
            fast = speed_lin > mpc.speed_floor  # else the direction is held (a crawl)
            if self._rest_ones is not None and not fast.all():
                # a trust region where the shifted plan crawls: the phi terms' gradient
                # there is 1 / speed_floor, a model only within about the floor
                # (SQPConfig.rest_damping)
                weight = np.repeat(np.where(fast, 0.0, self.config.sqp.rest_damping), 2)
                terms["rest_prox"] = GaussNewtonTerms(
                    self._rest_ones, -wbar[:, :2].reshape(-1), weight
                )
            # inscribed in real-time iteration (plans never too fast), circumscribed when
            # iterated to convergence (exact at the fixed point), see ``speed_polygon``
            normals, bound = speed_polygon(direction, mpc.v_max, outer=self._converged_mode)
            if self._converged_mode or self.config.sqp.crawl_cone:
                # crawling stages behind a faster one: no reversal against the held e
                crawl = ~fast & np.logical_or.accumulate(fast)
                if crawl.any() and self._converged_mode:
                    # e . w >= 0 there, relaxed to the linearisation point where it reverses
                    along = np.einsum("ij,ij->i", direction, wbar[:, :2])
                    forward = np.where(crawl, np.minimum(along, 0.0), -bound)
                elif crawl.any():
                    cone = crawl
        halfplanes = {}
        S = self.config.max_obstacles
        if S:
            k = centres.shape[0]
            if k:
                hp = circle_halfplanes(
                    xbar[None, 1:, :2], centres, (radii + self._keep_out)[:, None]
                )
            if k == S:  # every slot used: the arrays as they are
                normal, offset = hp.normal, hp.offset
            else:
                normal = np.zeros((S, N, 2))
                offset = np.zeros((S, N))
                if k:
                    normal[:k], offset[:k] = hp.normal, hp.offset
            halfplanes["obstacle"] = HalfPlaneTerms(normal, offset, self._obstacle_active[k])
        slots = self._robot_slots
        if slots and neighbours is not None:
            halfplanes["robot"] = robot_halfplanes(
                self.config.avoidance,
                self.robot_id,
                neighbours,
                xbar[1:, :2],
                self._keep_out,
                slots,
            )
            self._last_robot_terms = halfplanes["robot"]
        elif slots:
            halfplanes["robot"] = no_robot_terms(slots, N)
        band = None
        if formation is not None:
            band = self._formation_terms(xbar, formation, terms)
        if self.polar:  # the polar groups in factored form, the formation terms as they are
            terms = GaussNewtonGroups(polar_terms, terms)
        return ConvexSubproblem(
            state0=state,
            dynamics=self._dynamics,
            input_lower=lower,
            input_upper=upper,
            goal=self.goal,
            heading_targets=heading,
            effort_reference=reference,
            halfplanes=halfplanes,
            speed_normals=normals,
            speed_bound=bound if self.polar else 0.0,
            speed_forward=forward,
            speed_cone=cone,
            gauss_newton=terms,
            formation_band=band,
        )

    # -- formation (eq. 4.14) ----------------------------------------------------------
    def _formation_plans(self, messages, k):
        """Aligned plans of my formation neighbours: (desired (F,), states (F, N, nx),
        valid (F, N)), or None without formation neighbours or messages from them."""
        if not self._formation:
            return None
        by_sender = {m.sender: m for m in messages if m.sender in self._formation}
        if not by_sender:
            return None
        ids = sorted(by_sender)
        states, valid = align_many(
            [by_sender[j] for j in ids], k, self.horizon, self.config.avoidance.interpolate
        )
        desired = np.array([self._formation[j] for j in ids])
        return desired, states[:, 1:], valid[:, 1:]

    def _formation_terms(self, xbar, formation, terms: dict):
        """Add the formation Gauss–Newton terms to ``terms``; return the band rows."""
        cfg, N = self.config.formation, self.horizon
        F = cfg.max_neighbours
        desired, states, valid = formation
        C = desired.size
        mine = np.broadcast_to(xbar[1:, :2], (F, N, 2)).reshape(-1, 2)
        theirs = np.zeros((F, N, 2))
        theirs[:C] = states[..., :2]
        theirs[C:] = xbar[None, 1:, :2] + 1.0  # unused slots: any point, weight 0
        weight = np.zeros((F, N))
        weight[:C] = cfg.weight * valid
        d = np.zeros((F, N))
        d[:C] = desired[:, None]
        dist = distance_terms(mine, theirs.reshape(-1, 2), d.ravel(), weight.ravel())
        terms["form_dist"] = dist
        if self.nx == 3:
            head = np.zeros((F, N))
            head[:C] = states[..., 2]
            hweight = np.zeros((F, N))
            hweight[:C] = cfg.heading_weight * valid
            mine_head = np.broadcast_to(xbar[1:, 2], (F, N)).ravel()
            terms["form_head"] = heading_terms(mine_head, head.ravel(), hweight.ravel())
        if cfg.damping > 0 and C:
            p = xbar[1:, :2].reshape(-1)
            terms["form_damp"] = GaussNewtonTerms(
                np.ones((p.size, 1)), -p, np.full(p.size, cfg.damping)
            )
        if cfg.band is None:
            return None
        eps = np.where(weight > 0, cfg.band, np.inf)
        return dist.jacobian.reshape(F, N, 2), dist.constant.reshape(F, N), eps

    # -- pieces of the step ----------------------------------------------------------------
    def _merit(self, X, W, centres, radii, sub, formation) -> float:
        """True nonlinear cost of a plan plus the QP's own slack penalties on its true
        violations, row by row (l1 v + l2 v^2 per obstacle circle, robot half-plane, map
        bound and formation band row at each step; hard classes with a large weight).

        The converged mode's safeguard: Gauss–Newton SQP without it can drift (near the
        goal the direction of motion is undefined and flips between iterations).
        """
        from sqp_formation.reference import nonlinear_cost

        inputs = self._model_inputs(X, W)
        value = nonlinear_cost(
            self.config,
            self.goal,
            X,
            inputs,
            self._last_command,
            formation,
            rest_speed=self.config.mpc.speed_floor,
        )
        rel = self.config.relaxation
        pos = X[1:, :2]

        def penalty(v, r, price=None) -> float:  # v (..., N): violations per row and step
            v = np.maximum(v, 0.0)
            l1 = r.l1_weight if r.soft else 1e6
            if r.soft and price is not None:  # the rows' own factor (avoidance.give_way)
                l1 = l1 * price
            return float((l1 * v).sum() + r.l2_weight * (v * v).sum())

        if radii.size:
            d = pos[None] - centres
            value += penalty(
                radii[:, None] + self._keep_out - np.hypot(d[..., 0], d[..., 1]), rel.obstacle
            )
        robots = sub.halfplanes.get("robot")
        if robots is not None and robots.active.any():
            short = robots.offset - np.einsum("snk,nk->sn", robots.normal, pos)
            value += penalty(np.where(robots.active, short, 0.0), rel.robot, robots.price)
        if self.config.mpc.map_bounds is not None:
            (xmin, xmax), (ymin, ymax) = self.config.mpc.map_bounds
            lo, hi = np.array([xmin, ymin]), np.array([xmax, ymax])
            value += penalty(np.maximum(lo - pos, pos - hi).T, rel.map)
        band = self.config.formation.band
        if band is not None and formation is not None:
            desired, theirs, valid = formation
            d = pos[None] - theirs[..., :2]
            err = np.abs(np.hypot(d[..., 0], d[..., 1]) - desired[:, None]) - band
            value += penalty(np.where(valid, err, 0.0), rel.formation)
        return float(value)

    def _erratic(self, w: np.ndarray) -> bool:
        """Whether the direction of motion of a plan (internal inputs (N, nu)) turns by more
        than ``sqp.hold_check_turn`` rad between two consecutive stages that both move
        faster than the speed floor."""
        a, b = w[:, 0], w[:, 1]
        fast = np.hypot(a, b) > self.config.mpc.speed_floor
        both = fast[1:] & fast[:-1]
        if not both.any():
            return False
        # the angle between consecutive velocities, without arctan2 of each
        cross = a[:-1] * b[1:] - b[:-1] * a[1:]
        dot = a[:-1] * a[1:] + b[:-1] * b[1:]
        return bool(np.any(np.abs(np.arctan2(cross, dot))[both] > self.config.sqp.hold_check_turn))

    def _linearisation_point(
        self, state: np.ndarray, hold: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Previous plan shifted one step and started at ``state``; hold still if none."""
        N = self.horizon
        if self._states is None or hold:
            return np.tile(state, (N + 1, 1)), np.zeros((N, self.nu))
        xbar = np.concatenate([self._states[1:], self._states[-1:]])
        wbar = np.concatenate([self._inputs[1:], self._inputs[-1:]])
        xbar[0] = state
        return xbar, wbar

    def _last_internal_reference(self, state: np.ndarray) -> np.ndarray:
        """The exact part of Delta u_0's reference in the internal inputs."""
        if self.polar:
            return np.array([0.0, 0.0, self._last_command[2]])  # a, b: Gauss–Newton terms
        return self._last_command

    def _warm_start(self, xbar, wbar, cold: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        qp = self.qp
        if self._warm is None or cold:
            x, y = np.zeros(qp.n), None
        else:
            x = self._warm[0][qp.primal_shift]
            y = self._warm[1][qp.dual_shift]
        x[qp.state_slice] = xbar.ravel()
        x[qp.input_slice] = wbar.ravel()
        return x, y

    def _model_inputs(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """Internal inputs (N, nu) -> the model's inputs, [v, phi, omega] for the polar robot."""
        if not self.polar:
            return inputs.copy()
        return to_polar(states[:-1, 2], inputs, phi_at_rest=self._last_command[1])

    def _solve(self, state: np.ndarray, warm):
        """The QP as written, by the back-end, in world coordinates or (``solver.origin =
        "robot"``) in coordinates centred on the measured position."""
        qp = self.qp
        if not self._robot_origin:
            return self.backend.solve(warm[0], warm[1], hessian_changed=qp.has_gauss_newton)
        offset = qp.origin_offset(state[:2])
        with qp.shifted(offset):
            result = self.backend.solve(
                warm[0] - offset, warm[1], hessian_changed=qp.has_gauss_newton
            )
        return replace(result, x=result.x + offset)

    def _flown(self, state: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(states, inputs) of the plan the robot would fly with internal inputs w from
        ``state``: w clipped to the bounds, then rolled out."""
        inputs, states = self._clip_internal(w, self._rollout(state, w))
        return states, inputs

    def _rollout(self, state: np.ndarray, w: np.ndarray) -> np.ndarray:
        """States (N+1, nx) of internal inputs w (N, nu) flown from ``state`` (the internal
        model is linear: q_{n+1} = q_n + dt w_n)."""
        states = np.empty((w.shape[0] + 1, self.nx))
        states[0] = state
        states[1:] = state + self.config.mpc.dt * np.cumsum(w, axis=0)
        return states

    def _clip_internal(self, w: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inputs within their bounds and the speed disk, and the states they give.

        OSQP is only accurate to its tolerance, and in converged mode the circumscribed
        speed polygon lets the plan exceed v_max slightly off its facet centres: there, where
        clipping changes an input, the states are rolled out again (the internal model is
        linear: a cumulative sum).
        """
        clipped = np.minimum(np.maximum(w, self._lo), self._hi)  # np.clip, without its overhead
        if self.polar:
            v_max = self._v_max
            speed = np.hypot(clipped[:, 0], clipped[:, 1])
            if speed.max() > v_max:  # else every scale below would be exactly 1
                scale = np.minimum(_ONE, v_max / np.maximum(speed, _TINY_SPEED))
                clipped[:, :2] *= scale[:, None]
        if not self._converged_mode or np.array_equal(clipped, w):
            # real-time iteration's inscribed polygon: clipping only trims solver tolerance
            return clipped, states
        return clipped, self._rollout(states[0], clipped)

    def _fallback_plan(self, state) -> tuple[str, np.ndarray, np.ndarray]:
        """Previous plan shifted one step, its tail braking; braking when none is left."""
        N = self.horizon
        if self._inputs is None:
            inputs = np.zeros((N, self.nu))
            kind = "brake"
        else:
            inputs = np.concatenate([self._inputs[1:], np.zeros((1, self.nu))])
            kind = "shifted_plan" if np.any(inputs) else "brake"
        states = np.empty((N + 1, self.nx))  # re-predicted from the measured state
        states[0] = state
        for n in range(N):
            states[n + 1] = self.internal.step(states[n], inputs[n])
        return kind, states, inputs

    def _robot_violation(self, states) -> float:
        """Largest violation (m) of the robot half-planes of the last QP by the plan."""
        terms = self._last_robot_terms
        if terms is None or not terms.active.any():
            return 0.0
        pos = states[None, 1:, :2]
        short = terms.offset - np.einsum(
            "snk,snk->sn", terms.normal, np.broadcast_to(pos, terms.normal.shape)
        )
        return float(max(0.0, np.max(short, where=terms.active, initial=0.0)))

    def _violations(self, states, predicted, radii) -> dict[str, float]:
        """Largest violation (m) of the true constraints by the plan, per class."""
        out = {"obstacle": 0.0, "map": 0.0}
        pos = states[1:, :2]
        if radii.size:
            diff = pos - predicted
            reach = (radii + self._keep_out)[:, None]
            out["obstacle"] = max(0.0, float((reach - np.hypot(diff[..., 0], diff[..., 1])).max()))
        if self._map_box is not None:
            lo, hi = self._map_box
            out["map"] = max(0.0, float(np.maximum(lo - pos, pos - hi).max()))
        return out


__all__ = ["SQPController"]

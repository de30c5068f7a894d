"""What a driver is given (the controller's operations, the term setup) and returns."""

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from linearize import AffineDynamics
from sqp_formation.config import ControllerConfig
from sqp_formation.osqp_backend import QPSolution
from sqp_formation.status import SolveStatus
from sqp_formation.subproblem import ConvexSubproblem
from sqp_formation.terms import (
    FormationTerms,
    ObstacleHalfPlanes,
    PolarInputCosts,
    RobotHalfPlanes,
    Term,
    Tracking,
)


@dataclass(frozen=True)
class TermSetup:
    """What the terms are built from.

    Attributes
    ----------
    config : ControllerConfig
    robot_id : my id
    nx : state dimension
    polar : the polar robot (inputs [a, b, omega])
    dynamics : the internal model's affine form over the horizon
    lower, upper : (N, nu) bounds of the internal inputs
    """

    config: ControllerConfig
    robot_id: int
    nx: int
    polar: bool
    dynamics: AffineDynamics
    lower: np.ndarray
    upper: np.ndarray

    def common_terms(self, bounds: Term, polar_terms: list[Term]) -> list[Term]:
        """Tracking, ``bounds``, the polar input costs and ``polar_terms`` (polar robot
        only), obstacles, robots and formation: the order their blocks take in the QP."""
        cfg, N = self.config, self.config.mpc.horizon
        keep_out = cfg.robot.safety_radius
        terms: list[Term] = [Tracking(self.dynamics, self.polar), bounds]
        if self.polar:
            terms += [PolarInputCosts(cfg.mpc), *polar_terms]
        terms += [
            ObstacleHalfPlanes(cfg.max_obstacles, N, keep_out),
            RobotHalfPlanes(cfg.avoidance, self.robot_id, cfg.avoidance.slots, N, keep_out),
            FormationTerms(cfg.formation, N, self.nx),
        ]
        return terms


class Operations(Protocol):
    """What the controller does for a driver (``SQPController`` implements it)."""

    has_plan: bool

    def convexify(
        self, state, xbar, wbar, inputs, trust_scale: float = 1.0
    ) -> ConvexSubproblem:  # pragma: no cover - protocol
        """The subproblem linearised at (xbar (N+1, nx), wbar (N, nu))."""

    def solve_subproblem(self, sub, state, warm) -> QPSolution:  # pragma: no cover
        """Write ``sub`` into the QP and solve it from ``warm``; a raise is a failed solve."""

    def start_point(self, state, hold: bool = False):  # pragma: no cover
        """The previous plan shifted one step from ``state`` (or holding still)."""

    def warm_start(self, xbar, wbar, cold: bool = False):  # pragma: no cover
        """(x, y) to start the solver from."""

    def iterate(self, result: QPSolution):  # pragma: no cover
        """(states (N+1, nx), internal inputs (N, nu)) of a QP solution."""

    def clip(self, w, states, reroll: bool):  # pragma: no cover
        """Inputs within their bounds and the states they give."""

    def flown(self, state, w, reroll: bool):  # pragma: no cover
        """(states, inputs) the robot would fly with inputs ``w`` from ``state``."""

    def merit(self, states, inputs, gathered, sub) -> float:  # pragma: no cover
        """True cost plus the slack prices of the true violations (``truth.merit``)."""


class Tally:
    """Solver counts and times over the QPs of one step."""

    def __init__(self):
        self.qp_iterations = 0
        self.sqp_iterations = 0
        self.solver_time = 0.0
        self.solve_time = 0.0
        self.infeasible_qps = 0

    def solve(self, ops: Operations, sub, state, warm) -> QPSolution:
        """One QP, counted."""
        result = ops.solve_subproblem(sub, state, warm)
        self.sqp_iterations += 1
        self.qp_iterations += result.iterations
        self.solver_time += result.solver_time
        self.solve_time += result.solve_time
        self.infeasible_qps += result.status is SolveStatus.PRIMAL_INFEASIBLE
        return result


@dataclass(frozen=True)
class Drive:
    """What a driver hands back to the controller.

    Attributes
    ----------
    solution : the QP solution whose plan is flown, or None (every QP failed: fallback)
    states, inputs : (N+1, nx), (N, nu) internal inputs of that plan, clipped (None
        without a solution)
    status : status of that solution, else of the last QP solved
    qp_iterations, sqp_iterations : solver iterations and QPs over the step
    solver_time, solve_time : wall time in the solver's calls and its own reported time (s)
    recovered : the plan came from the recovery restart
    infeasible_qps : QPs reported primal infeasible over the step
    """

    solution: QPSolution | None
    states: np.ndarray | None
    inputs: np.ndarray | None
    status: SolveStatus
    qp_iterations: int
    sqp_iterations: int
    solver_time: float
    solve_time: float
    recovered: bool = False
    infeasible_qps: int = 0

    @classmethod
    def of(cls, tally: Tally, solution, states, inputs, status, recovered: bool) -> "Drive":
        """A ``Drive`` with ``tally``'s counts."""
        return cls(
            solution,
            states,
            inputs,
            status,
            tally.qp_iterations,
            tally.sqp_iterations,
            tally.solver_time,
            tally.solve_time,
            recovered,
            tally.infeasible_qps,
        )

"""What a driver is given (the controller's operations, the term setup) and returns."""

from dataclasses import dataclass

import numpy as np

from linearize import AffineDynamics
from sqp_formation.config import ControllerConfig
from sqp_formation.osqp_backend import QPSolution
from sqp_formation.records import fast_init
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
        terms: list[Term] = [Tracking(self.dynamics, self.polar), bounds]
        if self.polar:
            terms += [PolarInputCosts(cfg.mpc), *polar_terms]
        terms += [
            # obstacles keep r_safety, robots r_safety + avoidance.safety_margin
            ObstacleHalfPlanes(cfg.max_obstacles, N, cfg.robot.safety_radius),
            RobotHalfPlanes(
                cfg.avoidance, self.robot_id, cfg.avoidance.slots, N, cfg.robot_keep_out
            ),
            FormationTerms(cfg.formation, N, self.nx),
        ]
        return terms


class Operations:
    """What the controller does for a driver (``SQPController`` derives from it and
    implements every method; the methods here only document the interface).

    A plain base class, not a ``typing.Protocol``: deriving from a protocol would give the
    controller the protocol's metaclass, which slows the control step
    (docs/benchmarks.md).

    Shapes: states (N+1, nx), internal inputs (N, nu) ([a, b, omega] for the polar robot),
    x and y the QP's primal (n,) and dual (m,) vectors.

    Attributes
    ----------
    has_plan : whether a previous plan exists to shift
    goal : (nx,) the goal state
    """

    has_plan: bool
    goal: np.ndarray

    def convexify(
        self, state, xbar, wbar, gathered, trust_scale: float = 1.0
    ) -> ConvexSubproblem:  # pragma: no cover - interface
        """The convex subproblem linearised at (``xbar``, ``wbar``).

        Parameters
        ----------
        state : (nx,) measured state
        xbar, wbar : the linearisation point's states and internal inputs
        gathered : the step's ``problem.StepInputs`` (obstacles, neighbours, formation)
        trust_scale : factor on the trust region (trust-region driver; 1 elsewhere)
        """

    def solve_subproblem(self, sub, state, warm) -> QPSolution:  # pragma: no cover
        """Write ``sub`` into the QP and solve it; a back-end that raises is a failed solve.

        Parameters
        ----------
        sub : the ``ConvexSubproblem`` to solve
        state : (nx,) measured state (the origin of the robot-centred coordinates)
        warm : (x, y or None) to start the solver from
        """

    def start_point(self, state, hold: bool = False):  # pragma: no cover
        """(states, inputs): the previous plan shifted one step and started at ``state``.

        Parameters
        ----------
        state : (nx,) measured state
        hold : hold still at ``state`` instead (also when there is no plan)
        """

    def warm_start(self, xbar, wbar, cold: bool = False):  # pragma: no cover
        """(x, y or None) to start the solver from: the last solution shifted one stage
        with the linearisation point's states and inputs.

        Parameters
        ----------
        xbar, wbar : the linearisation point's states and internal inputs
        cold : start from zeros (and no dual) instead of the last solution
        """

    def iterate(self, result: QPSolution):  # pragma: no cover
        """(states, internal inputs) of the QP solution ``result``."""

    def clip(self, w, states, reroll: bool):  # pragma: no cover
        """(inputs, states): ``w`` within the input bounds and the speed disk.

        Parameters
        ----------
        w : internal inputs to clip
        states : the states they give
        reroll : roll the states out again where clipping changed an input
        """

    def flown(self, state, w, reroll: bool):  # pragma: no cover
        """(states, inputs) the robot would fly with inputs ``w`` from ``state``.

        Parameters
        ----------
        state : (nx,) measured state
        w : internal inputs, clipped before they are rolled out
        reroll : as in ``clip``
        """

    def merit(self, X, W, gathered, sub) -> float:  # pragma: no cover
        """True cost of the plan (``X``, ``W``) plus the QP's slack prices on its true
        violations (``truth.merit``).

        Parameters
        ----------
        X, W : the plan's states and internal inputs
        gathered : the step's ``problem.StepInputs``
        sub : the subproblem whose robot rows price the robot violations
        """


class Tally:
    """Solver counts and times over the QPs of one step."""

    def __init__(self):
        self.qp_iterations = 0
        self.sqp_iterations = 0
        self.solver_time = 0.0
        self.solve_time = 0.0
        self.infeasible_qps = 0

    def solve(self, ops: Operations, sub, state, warm) -> QPSolution:
        """One QP solved by ``ops.solve_subproblem(sub, state, warm)``, counted.

        Parameters
        ----------
        ops : the controller
        sub, state, warm : as in ``Operations.solve_subproblem``
        """
        result = ops.solve_subproblem(sub, state, warm)
        self.sqp_iterations += 1
        self.qp_iterations += result.iterations
        self.solver_time += result.solver_time
        self.solve_time += result.solve_time
        self.infeasible_qps += result.status is SolveStatus.PRIMAL_INFEASIBLE
        return result


@fast_init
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
        """A ``Drive`` of ``solution``, ``states``, ``inputs``, ``status`` and
        ``recovered`` (the attributes of the same names) with ``tally``'s counts."""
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

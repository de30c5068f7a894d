"""What one control step returns."""

from dataclasses import dataclass, field

import numpy as np

from sqp_formation.records import fast_init
from sqp_formation.status import SolveStatus


@fast_init
@dataclass(frozen=True)
class StepResult:
    """Outcome of ``SQPController.step``.

    Attributes
    ----------
    command : (nu,) input u_0 to apply now; always finite and within the input bounds
    plan_states : (N+1, nx) predicted states q(0|k) .. q(N|k)
    plan_inputs : (N, nu) predicted inputs u(0|k) .. u(N-1|k)
    status : status of the last QP solved this step
    fallback : None when the QP solution was used, else "shifted_plan" (the previous plan
        shifted one step) or "brake" (that plan is used up: zero speed)
    qp_iterations : ADMM iterations over all QPs of this step
    sqp_iterations : QPs solved this step (1 in real-time-iteration mode)
    step_time : wall time of the whole control step (s)
    solver_time : wall time inside the QP solver's calls: value update (with OSQP's
        numeric refactorisation), warm start and solve (s)
    solve_time : the solver's self-reported time, OSQP's info.run_time (s)
    violations : largest violation (m) of the true (circular / box) constraints by the plan,
        per constraint class ("obstacle", "map", "robot")
    recovered : the QP around the shifted plan failed and the one linearised around holding
        still at the measured state gave the solution
    message : the ``PlanMessage`` this robot shares after the step
    neighbours : neighbours constrained this step
    slack : summed slack (m) of each softened constraint class ("obstacle", "robot",
        "map", "formation") in the solution used; empty after a fallback
    multipliers : largest multiplier |y| (the solver's dual) of each constraint class's
        rows in the solution used, in cost units per m: an L1 penalty above a hard class's
        largest multiplier reproduces the hard solution (exact penalty); empty after a
        fallback
    infeasible_qps : QPs of this step that the solver reported primal infeasible
    phases : wall time (s) of the step by phase, for the QP controller "linearise",
        "write", "solve", "check" and "rest" (they sum to ``step_time``); empty where a
        controller does not measure them
    """

    command: np.ndarray
    plan_states: np.ndarray
    plan_inputs: np.ndarray
    status: SolveStatus
    fallback: str | None
    qp_iterations: int
    sqp_iterations: int
    step_time: float
    solver_time: float
    solve_time: float
    violations: dict[str, float] = field(default_factory=dict)
    recovered: bool = False
    message: object = None
    neighbours: int = 0
    slack: dict[str, float] = field(default_factory=dict)
    multipliers: dict[str, float] = field(default_factory=dict)
    infeasible_qps: int = 0
    phases: dict[str, float] = field(default_factory=dict)

    @property
    def used_fallback(self) -> bool:
        """True when the command came from the fallback, not from this step's QP."""
        return self.fallback is not None

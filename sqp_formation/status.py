"""Outcome of one QP solve, independent of the back-end's own numbering."""

from enum import StrEnum


class SolveStatus(StrEnum):
    """What happened to one QP.

    Only ``SOLVED`` and ``SOLVED_INACCURATE`` (after our own residual check) give a usable
    solution; every other value triggers the controller's fallback.
    """

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    MAX_ITER = "max_iter_reached"
    TIME_LIMIT = "time_limit_reached"
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"
    NON_CONVEX = "non_convex"
    NUMERICAL_ERROR = "numerical_error"  # NaN/inf or finite garbage in the solution
    RESIDUAL_CHECK_FAILED = "residual_check_failed"  # solver said solved; our check did not
    INTERRUPTED = "interrupted"
    SOLVER_ERROR = "solver_error"  # the back-end raised: a failed solve, not a crashed loop
    UNSOLVED = "unsolved"

    @property
    def usable(self) -> bool:
        """True for ``SOLVED`` and ``SOLVED_INACCURATE``: the solution may be used."""
        # members are singletons: identity, without StrEnum's string comparison
        return self is SolveStatus.SOLVED or self is SolveStatus.SOLVED_INACCURATE

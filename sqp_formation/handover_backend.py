"""OSQP first, PIQP for the QPs OSQP has not solved within a few ADMM iterations.

OSQP's warm-started ADMM solves most of our QPs at its first or second termination check
(25 or 50 iterations), but the QPs where the active set changes (a neighbour or an
obstacle coming into reach, a crossing) take 100 to 600 iterations: the tail of the
control step. PIQP's interior-point method takes about 10 iterations (up to 14) on every
QP at ``piqp_eps`` 1e-6, at a nearly constant cost close to OSQP's median one. So OSQP
gets ``handover_iterations`` iterations (its ``max_iter``, in each of its calls: the
refinement continuation too); a QP it has not *solved* by then goes to a persistent PIQP
back-end with the same values.
The others pay those iterations plus one PIQP solve, which bounds the step's tail.

A QP OSQP solves in time is solved exactly as ``OSQPBackend`` with that ``max_iter``
solves it, which is not always the default back-end's answer: the continuation stops at
the cap, and OSQP carries its adapted step size rho from solve to solve, which the solves
cut short change.

What goes to PIQP: every status but ``SOLVED`` from OSQP (``MAX_ITER``,
``SOLVED_INACCURATE`` at the limit, an infeasibility verdict, a failed residual check,
...), except ``TIME_LIMIT`` and ``INTERRUPTED``, which end the solve as they are. PIQP's
solution is used when our acceptance test passes it; else OSQP's answer stands (usable
or not: the controller then takes its fallback), with PIQP's time and iterations added,
and with PIQP's status where it is an infeasibility verdict (an interior point's verdict
on the QP, where OSQP's status after its cap only says it stopped).
A PIQP that raises is a failed PIQP solve, not a crashed step, unless it raises
``DimensionError`` (the QP's structure no longer matches the set-up): that propagates,
and the controller reports a solver error.

Under ``solver.time_limit`` the hand-over happens only while OSQP's calls have used less
than the limit. PIQP 0.7 has no time limit of its own, so a PIQP solve itself is not cut
short: the limit bounds OSQP's part, and PIQP adds its (nearly constant) solve time. PIQP
is set up at the first hand-over, which costs more than its later updates.
"""

import dataclasses
import time

import numpy as np

from sqp_formation.config import SolverConfig
from sqp_formation.errors import DimensionError
from sqp_formation.mpc_qp import MPCQuadraticProgram
from sqp_formation.osqp_backend import OSQPBackend, QPSolution
from sqp_formation.status import SolveStatus

_KEEP = (SolveStatus.SOLVED, SolveStatus.TIME_LIMIT, SolveStatus.INTERRUPTED)
_VERDICTS = (SolveStatus.PRIMAL_INFEASIBLE, SolveStatus.DUAL_INFEASIBLE)


class HandoverBackend:
    """``OSQPBackend`` limited to ``settings.handover_iterations``, then ``PIQPBackend``.

    Parameters
    ----------
    qp : the QP whose pattern is fixed; both back-ends read its value buffers
    settings : as for ``OSQPBackend``; OSQP's ``max_iter`` becomes
        ``min(max_iter, handover_iterations)``, PIQP reads ``piqp_eps``, ``max_iter``
        and the acceptance test's settings

    Attributes
    ----------
    handovers : QPs handed to PIQP so far
    piqp_answers : of those, the ones whose PIQP answer was used
    """

    name = "osqp+piqp"

    def __init__(self, qp: MPCQuadraticProgram, settings: SolverConfig):
        from sqp_formation.piqp_backend import PIQPBackend

        self.qp = qp
        self.settings = settings
        limit = min(settings.max_iter, settings.handover_iterations)
        self.osqp = OSQPBackend(qp, dataclasses.replace(settings, max_iter=limit))
        self.piqp = PIQPBackend(qp, settings)
        self.handovers = 0
        self.piqp_answers = 0
        self._hessian_sent = False  # PIQP has P's current values

    def solve(
        self, warm_x: np.ndarray, warm_y: np.ndarray | None, hessian_changed: bool
    ) -> QPSolution:
        """OSQP's solve; PIQP's when OSQP has not solved the QP and PIQP does.

        Parameters
        ----------
        warm_x : (n,) primal warm start (OSQP's; PIQP has none)
        warm_y : (m,) dual warm start, or None for zeros
        hessian_changed : P's values changed since the last solve

        Returns
        -------
        QPSolution
            The answer used. After a hand-over, its ``iterations``, ``solver_time`` and
            ``solve_time`` add OSQP's and PIQP's (ADMM plus interior-point iterations),
            whichever answer is used.
        """
        if hessian_changed:
            self._hessian_sent = False
        first = self.osqp.solve(warm_x, warm_y, hessian_changed)
        limit = self.settings.time_limit
        if first.status in _KEEP or (limit > 0 and first.solver_time >= limit):
            return first
        self.handovers += 1
        started = time.perf_counter()
        try:
            # PIQP is sent P only when it changed since PIQP's own last solve (the first
            # solve sets PIQP up with every value)
            second = self.piqp.solve(warm_x, warm_y, not self._hessian_sent)
        except DimensionError:
            raise
        except Exception:
            wall = time.perf_counter() - started
            return dataclasses.replace(first, solver_time=first.solver_time + wall)
        self._hessian_sent = True
        total = {
            "iterations": first.iterations + second.iterations,
            "solver_time": first.solver_time + second.solver_time,
            "solve_time": first.solve_time + second.solve_time,
        }
        if not second.status.usable:
            if second.status in _VERDICTS:  # PIQP's infeasibility verdict, not OSQP's cap
                total["status"] = second.status
            return dataclasses.replace(first, **total)
        self.piqp_answers += 1
        return dataclasses.replace(second, **total)


__all__ = ["HandoverBackend"]

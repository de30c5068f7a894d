"""The QPs one robot solves in a real closed loop, captured for replay through back-ends.

Robot 0's OSQP back-end (the default one, warm-started as the loop runs it) keeps a copy of
every QP's values, its warm start and Hessian flag, and OSQP's solution; the other robots
fly plain ``OSQPBackend``. ``load`` writes captured values back into the QP object.
"""

from typing import NamedTuple

import numpy as np

from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation.controller import SQPController
from sqp_formation.osqp_backend import OSQPBackend


class Captured(NamedTuple):
    """One QP as robot 0's back-end was given it."""

    values: tuple  # (P.data, q, A.data, l, u), copies
    warm_x: np.ndarray
    warm_y: np.ndarray | None
    hessian_changed: bool


class _Recorder(OSQPBackend):
    """OSQP as the closed loop uses it, keeping every QP it is given and its solution."""

    def __init__(self, qp, settings, log, solutions):
        super().__init__(qp, settings)
        self.log, self.solutions = log, solutions

    def solve(self, warm_x, warm_y, hessian_changed):
        qp = self.qp
        values = (qp.P.data.copy(), qp.q.copy(), qp.A.data.copy(), qp.l.copy(), qp.u.copy())
        warm_y = None if warm_y is None else warm_y.copy()
        self.log.append(Captured(values, warm_x.copy(), warm_y, hessian_changed))
        solution = super().solve(warm_x, warm_y, hessian_changed)
        self.solutions.append(solution)
        return solution


def capture(name: str, settings: tuple = ()):
    """Robot 0's QP object, its captured QPs (``Captured``) and OSQP's solutions of them in
    a closed loop of scenario ``name`` with ``settings`` (``--set`` assignments)."""
    log, qps, solutions = [], [], []

    def factory(config, goal, robot_id):
        def backend(qp, solver_settings):
            if robot_id == 0:
                qps.append(qp)
                return _Recorder(qp, solver_settings, log, solutions)
            return OSQPBackend(qp, solver_settings)

        return SQPController(config, goal, robot_id, backend=backend)

    simulate(load_scenario(name).with_settings(list(settings)), controller_factory=factory)
    assert len(qps) == 1 and len(log) > 10
    return qps[0], log, solutions


def load(qp, values) -> None:
    """Write captured ``values`` (P.data, q, A.data, l, u) into ``qp``'s buffers."""
    P, q, A, lower, upper = values
    qp.P.data[:], qp.q[:], qp.A.data[:], qp.l[:], qp.u[:] = P, q, A, lower, upper

"""The nonlinear reference: the per-robot MPC solved as the original non-convex NLP.

``SQPController`` convexifies one robot's optimal control problem (thesis eq. 4.10 with
the costs 4.6, 4.9 and 4.14) and solves a QP per step; ``ReferenceController`` solves the
same problem without convexification (SLSQP, analytic derivatives), so that the convex
controller can be compared with the problem it approximates. Both are scored by
``sqp_formation.truth``. The problem and its solution are described in docs/accuracy.md.

Modules: ``step_problem`` (what constrains a step), ``rows`` (the NLP's inequality rows
and their slacks), ``nlp`` and ``transcriptions`` (the NLP as dense functions of its
variables), ``solvers`` (SLSQP and IPOPT adapters), ``solve`` (one checked solve),
``initial_guess`` and ``controller`` (``ReferenceController``).
"""

from sqp_formation.problem import FormationTargets, RobotCircles, formation_targets
from sqp_formation.truth import nonlinear_cost
from sqp_formation.truth import violations as constraint_violation

from .controller import ReferenceController
from .rows import build_rows
from .solvers import ADAPTERS
from .step_problem import StepProblem, robot_constraints
from .transcriptions import NLP_CLASSES

_build_rows = build_rows  # tests/test_neighbours.py imports this name (requests.md)

SOLVERS = tuple(ADAPTERS)
"""The NLP solvers ``ReferenceController`` accepts."""
TRANSCRIPTIONS = tuple(NLP_CLASSES)
"""The transcriptions ``ReferenceController`` accepts."""

__all__ = [
    "SOLVERS",
    "TRANSCRIPTIONS",
    "FormationTargets",
    "ReferenceController",
    "RobotCircles",
    "StepProblem",
    "constraint_violation",
    "formation_targets",
    "nonlinear_cost",
    "robot_constraints",
]

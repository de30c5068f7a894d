"""The convexified subproblem of one SQP iteration, as plain data.

The controller builds it from the ``linearize`` terms; ``MPCQuadraticProgram.write``
copies it into the QP buffers, and tests can rebuild the same problem independently
(in cvxpy) from it.
"""

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from linearize import AffineDynamics, GaussNewtonTerms
from sqp_formation.records import fast_init


@fast_init
@dataclass(frozen=True)
class HalfPlaneTerms:
    """Half-plane rows normal . p_k >= offset for S slots x stages k = 1..N.

    Attributes
    ----------
    normal : (S, N, 2) unit normals (world frame)
    offset : (S, N) offsets (m)
    active : (S, N) bool; inactive rows get infinite bounds (the pattern stays fixed)
    price : (S, N) factor on the rows' slack weight, or None for 1 everywhere
    """

    normal: np.ndarray
    offset: np.ndarray
    active: np.ndarray
    price: np.ndarray | None = None


@fast_init
@dataclass(frozen=True)
class ConvexSubproblem:
    """One QP of the sequence.

    Attributes
    ----------
    state0 : (nx,) measured state q(0|k)
    dynamics : affine model around the linearisation point, N stages
    input_lower, input_upper : (N, nu) input bounds, intersected with the trust region
    goal : (nx,) goal state
    heading_targets : (N+1,) goal heading (rad) unwrapped next to each stage's
        linearisation heading (None for the single integrator)
    effort_reference : (nu,) the input Delta u_0 is measured against (its exact part)
    halfplanes : per constraint class ("obstacle", "robot")
    speed_normals, speed_bound : the polar robot's speed polygon, (N, 4, 2) and m/s
    speed_forward : (N,) lower bounds of the first facet row, whose normal is the
        linearisation direction e (the circumscribed polygon), or None (-bound): 0 at
        stages linearised at a crawl behind a faster one, e . w >= 0, the linearisation of
        v >= 0 (eq. 4.8d), which keeps a QP from reversing such a stage; e . wbar there
        when the linearisation point is itself reversed, so that it stays feasible within
        any trust region (see ``SQPController``)
    speed_cone : (N,) bool or None: at these stages the inscribed polygon's facets at
        +-22.5 degrees from e get the lower bound 0, which keeps w within 67.5 degrees of e
        (``SQPConfig.crawl_cone``)
    gauss_newton : linearised costs: the polar robot's phi, Delta v, Delta phi
        ("phi", "dv", "dphi") and the formation terms ("form_dist", "form_head"); the
        controller gives a ``GaussNewtonGroups``, which holds the polar groups in factored
        form (written into the QP from those) and reads like a dict of them
    formation_band : (J (F, N, 2), d (F, N), eps (F, N)) of the band rows, or None
    """

    state0: np.ndarray
    dynamics: AffineDynamics
    input_lower: np.ndarray
    input_upper: np.ndarray
    goal: np.ndarray
    heading_targets: np.ndarray | None
    effort_reference: np.ndarray
    halfplanes: dict[str, HalfPlaneTerms] = field(default_factory=dict)
    speed_normals: np.ndarray | None = None
    speed_bound: float = 0.0
    speed_forward: np.ndarray | None = None
    speed_cone: np.ndarray | None = None
    gauss_newton: Mapping[str, GaussNewtonTerms] = field(default_factory=dict)
    formation_band: tuple | None = None

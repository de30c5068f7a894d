"""What every term shares: the point it is linearised at, the QP structure it declares,
and the parts of the subproblem it writes."""

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from linearize import GaussNewtonGroups, GaussNewtonTerms, PolarInputTerms
from sqp_formation.mpc_qp import GaussNewtonBlock, QPStructure
from sqp_formation.neighbours import NeighbourPlans
from sqp_formation.records import fast_init
from sqp_formation.subproblem import ConvexSubproblem, HalfPlaneTerms


@fast_init
@dataclass(frozen=True)
class LinearisationPoint:
    """Where one SQP iteration linearises, and what the world gave this step.

    Attributes
    ----------
    state : (nx,) measured state q(0|k)
    xbar : (N+1, nx) states of the linearisation point (the shifted plan, or an iterate)
    wbar : (N, nu) its internal inputs ([a, b, omega] for the polar robot)
    last_command : (nu,) the model inputs applied last step
    goal : (nx,) goal state
    centres : (S, N, 2) obstacles given a slot, predicted over the horizon (m)
    radii : (S,) their radii (m)
    neighbours : the neighbours' aligned plans, or None (no robot rows)
    formation : the formation neighbours' aligned plans (desired (F,), states (F, N, nx),
        valid (F, N)), or None
    trust_scale : factor on the trust region (1 = its configured size)
    direction, speed, fast : the polar robot's direction of motion (N, 2), linearisation
        speed (N,) m/s and whether it is above the speed floor (N,) bool
        (``linearize.velocity_directions``); None for the single integrator
    """

    state: np.ndarray
    xbar: np.ndarray
    wbar: np.ndarray
    last_command: np.ndarray
    goal: np.ndarray
    centres: np.ndarray
    radii: np.ndarray
    neighbours: NeighbourPlans | None = None
    formation: tuple | None = None
    trust_scale: float = 1.0
    direction: np.ndarray | None = None
    speed: np.ndarray | None = None
    fast: np.ndarray | None = None


@dataclass
class SubproblemParts:
    """The pieces of a ``ConvexSubproblem`` as the terms write them.

    Attributes
    ----------
    fields : ``ConvexSubproblem`` keyword arguments written so far
    halfplanes : constraint class -> ``HalfPlaneTerms``
    gauss_newton : group name -> ``GaussNewtonTerms`` (the polar groups excepted)
    polar : the polar input groups in factored form, or None
    """

    fields: dict = field(default_factory=dict)
    halfplanes: dict[str, HalfPlaneTerms] = field(default_factory=dict)
    gauss_newton: dict[str, GaussNewtonTerms] = field(default_factory=dict)
    polar: PolarInputTerms | None = None


class StructureBuilder:
    """Collects the QP blocks the terms declare, in declaration order.

    Parameters
    ----------
    polar : inputs are the polar robot's world velocity [a, b, omega]
    """

    def __init__(self, polar: bool):
        self.polar = polar
        self.halfplanes: dict[str, int] = {}
        self.gauss_newton: list[GaussNewtonBlock] = []
        self.formation_slots = 0
        self.formation_band = False

    def add_halfplanes(self, name: str, slots: int) -> None:
        """A constraint class ``name`` with ``slots`` half-plane rows at every predicted
        step."""
        self.halfplanes[name] = int(slots)

    def add_gauss_newton(self, blocks: Sequence[GaussNewtonBlock]) -> None:
        """Gauss–Newton groups ``blocks``, summed into P in this order."""
        self.gauss_newton.extend(blocks)

    def add_formation(self, slots: int, band: bool) -> None:
        """``slots`` formation-neighbour slots, and the band rows if ``band``."""
        self.formation_slots, self.formation_band = int(slots), bool(band)

    def build(self) -> QPStructure:
        """The frozen ``QPStructure``."""
        return QPStructure(
            halfplanes=dict(self.halfplanes),
            polar=self.polar,
            gauss_newton=tuple(self.gauss_newton),
            formation_slots=self.formation_slots,
            formation_band=self.formation_band,
        )


class Term:
    """One piece of the convexified problem.

    ``declare`` registers the term's QP blocks at setup; ``contribute`` writes its values,
    linearised at ``point``, into ``parts``. A term that declares nothing only writes
    values into blocks that always exist (bounds, cost vectors).
    """

    def declare(self, builder: StructureBuilder) -> None:
        """Register this term's QP blocks (default: none).

        Parameters
        ----------
        builder : collects the blocks of every term, at setup
        """

    def contribute(self, point: LinearisationPoint, parts: SubproblemParts) -> None:
        """Write this term's values into the subproblem.

        Parameters
        ----------
        point : where the step linearises, and what the world gave it
        parts : the subproblem's pieces, written in place
        """
        raise NotImplementedError


def declare_all(terms: Sequence[Term], polar: bool) -> QPStructure:
    """The QP structure that ``terms`` declare, in their order (``polar``: inputs are the
    polar robot's [a, b, omega])."""
    builder = StructureBuilder(polar)
    for term in terms:
        term.declare(builder)
    return builder.build()


def assemble(terms: Sequence[Term], point: LinearisationPoint) -> ConvexSubproblem:
    """The convex subproblem at ``point``: every term of ``terms`` writes its part, in
    order."""
    parts = SubproblemParts()
    for term in terms:
        term.contribute(point, parts)
    gauss_newton = parts.gauss_newton
    if parts.polar is not None:  # the polar groups in factored form, the others as they are
        gauss_newton = GaussNewtonGroups(parts.polar, gauss_newton)
    return ConvexSubproblem(**parts.fields, halfplanes=parts.halfplanes, gauss_newton=gauss_newton)

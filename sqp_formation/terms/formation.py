"""The formation cost (eq. 4.14) as Gauss–Newton terms, its damping and its band rows."""

import numpy as np

from linearize import GaussNewtonTerms
from linearize.formation import distance_terms, heading_terms
from sqp_formation.config import FormationConfig
from sqp_formation.messages import HEADING_COLUMN
from sqp_formation.mpc_qp import GaussNewtonBlock
from sqp_formation.problem import has_heading
from sqp_formation.terms.base import LinearisationPoint, StructureBuilder, SubproblemParts, Term


def formation_blocks(slots: int, nx: int) -> tuple[GaussNewtonBlock, ...]:
    """Groups "form_dist" (my position against each of the ``slots`` formation slots',
    F x N residuals), "form_head" (headings, when the state dimension ``nx`` is 3) and
    "form_damp" (a proximal term on my positions)."""

    def positions(states, inputs):
        N = inputs.shape[0]
        return np.broadcast_to(states[None, 1:, :2], (slots, N, 2)).reshape(-1, 2)

    def headings(states, inputs):
        N = inputs.shape[0]
        return np.broadcast_to(states[None, 1:, 2:3], (slots, N, 1)).reshape(-1, 1)

    def damping(states, inputs):
        return states[1:, :2].reshape(-1, 1)

    blocks = [GaussNewtonBlock("form_dist", positions)]
    if nx == 3:
        blocks.append(GaussNewtonBlock("form_head", headings))
    blocks.append(GaussNewtonBlock("form_damp", damping))
    return tuple(blocks)


class FormationTerms(Term):
    """w_f (||p_i - p_j|| - d_ij)^2 and the heading alignment towards each formation
    neighbour's aligned plan (eq. 4.14), linearised; a damping term on my positions while
    I have formation neighbours; and, with ``FormationConfig.band``, the rows
    |d_ij - d_bar_ij| <= epsilon in their linearised form.

    Parameters
    ----------
    formation : FormationConfig (slots F, weights, damping, band)
    horizon : N
    nx : state dimension (3: headings are aligned too)
    """

    def __init__(self, formation: FormationConfig, horizon: int, nx: int):
        self.cfg, self.horizon, self.nx = formation, horizon, nx

    def declare(self, builder: StructureBuilder) -> None:
        """The formation groups and, with a band, its rows."""
        F = self.cfg.max_neighbours
        builder.add_formation(F, self.cfg.band is not None)
        if F:
            builder.add_gauss_newton(formation_blocks(F, self.nx))

    def contribute(self, point: LinearisationPoint, parts: SubproblemParts) -> None:
        """The terms against the neighbours whose plans arrived; unused slots weigh 0."""
        if point.formation is None:
            return
        cfg, N, xbar = self.cfg, self.horizon, point.xbar
        F = cfg.max_neighbours
        desired, states, valid = point.formation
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
        gn = parts.gauss_newton
        gn["form_dist"] = dist
        if self.nx == 3 and has_heading(states):
            head = np.zeros((F, N))
            head[:C] = states[..., HEADING_COLUMN]
            hweight = np.zeros((F, N))
            hweight[:C] = cfg.heading_weight * valid
            mine_head = np.broadcast_to(xbar[1:, 2], (F, N)).ravel()
            gn["form_head"] = heading_terms(mine_head, head.ravel(), hweight.ravel())
        if cfg.damping > 0 and C:
            p = xbar[1:, :2].reshape(-1)
            gn["form_damp"] = GaussNewtonTerms(
                np.ones((p.size, 1)), -p, np.full(p.size, cfg.damping)
            )
        if cfg.band is not None:
            eps = np.where(weight > 0, cfg.band, np.inf)
            parts.fields["formation_band"] = (
                dist.jacobian.reshape(F, N, 2),
                dist.constant.reshape(F, N),
                eps,
            )

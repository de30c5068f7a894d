"""The speed disk ||(a, b)|| <= v_max as a polygon aligned with the direction of motion,
with the rows that keep a crawling stage from reversing."""

import numpy as np

from linearize import speed_polygon
from sqp_formation.terms.base import LinearisationPoint, SubproblemParts, Term

CRAWL_ROWS = (None, "cone", "forward")


class SpeedPolygon(Term):
    """The polar robot's speed polygon (eq. 4.8d in the internal inputs).

    At stages linearised below the speed floor behind a faster one (a robot slowing down)
    the Gauss–Newton terms see a velocity reversed along the held direction e only as a
    cheap negative speed, while in the thesis's inputs it is phi turned by pi, which
    R_eff's Delta phi weight makes dear. ``crawl`` protects those stages:

    - ``"cone"``: the inscribed polygon's facets at +-22.5 degrees from e get the lower
      bound 0, which keeps w within 67.5 degrees of e (a value change only);
    - ``"forward"``: e . w >= 0, the linearisation of v >= 0, relaxed to e . wbar where the
      point itself reverses, so that the row stays feasible inside any trust region;
    - None: no such rows.

    Parameters
    ----------
    v_max : speed bound (m/s)
    outer : circumscribed polygon (exact at a converged SQP's fixed point) instead of the
        inscribed one (a plan never exceeds v_max), see ``linearize.speed_polygon``
    crawl : None, "cone" or "forward"
    """

    def __init__(self, v_max: float, outer: bool = False, crawl: str | None = None):
        if crawl not in CRAWL_ROWS:
            raise ValueError(f"crawl: expected one of {CRAWL_ROWS}, got {crawl!r}")
        self.v_max, self.outer, self.crawl = v_max, outer, crawl

    def contribute(self, point: LinearisationPoint, parts: SubproblemParts) -> None:
        """The polygon's normals and bound, and the crawl rows where a stage crawls."""
        normals, bound = speed_polygon(point.direction, self.v_max, outer=self.outer)
        f = parts.fields
        f["speed_normals"], f["speed_bound"] = normals, bound
        if self.crawl is None:
            return
        fast = point.fast
        if np.count_nonzero(fast) == fast.size:  # fast.all(): no stage crawls
            return
        crawl = ~fast & np.logical_or.accumulate(fast)
        if not np.count_nonzero(crawl):
            return
        if self.crawl == "cone":
            f["speed_cone"] = crawl
        else:
            along = np.einsum("ij,ij->i", point.direction, point.wbar[:, :2])
            f["speed_forward"] = np.where(crawl, np.minimum(along, 0.0), -bound)

"""Input bounds (eq. 4.8d in the internal inputs) and the trust region that narrows them."""

import numpy as np

from sqp_formation.terms.base import LinearisationPoint, SubproblemParts, Term


class InputBounds(Term):
    """The plain input bounds: the same arrays every iteration (written once).

    Parameters
    ----------
    lower, upper : (N, nu) bounds of the internal inputs (a, b within the speed disk's box)
    """

    def __init__(self, lower: np.ndarray, upper: np.ndarray):
        self.lower, self.upper = lower, upper

    def contribute(self, point: LinearisationPoint, parts: SubproblemParts) -> None:
        """The bounds as they are."""
        parts.fields["input_lower"] = self.lower
        parts.fields["input_upper"] = self.upper


class TrustRegion(Term):
    """Input bounds intersected with a box around the linearisation point.

    The box's half-width is ``radius * point.trust_scale`` (nu,), the driver's scale; the
    bounds are kept consistent (upper >= lower) even where the point lies outside them.

    Parameters
    ----------
    lower, upper : (N, nu) bounds of the internal inputs
    radius : (nu,) half-width of the box at scale 1 (``SQPConfig.trust_region`` times
        the input range)
    """

    def __init__(self, lower: np.ndarray, upper: np.ndarray, radius: np.ndarray):
        self.lower, self.upper, self.radius = lower, upper, radius

    def contribute(self, point: LinearisationPoint, parts: SubproblemParts) -> None:
        """Bounds within the trust region around ``point.wbar``."""
        trust = self.radius * point.trust_scale
        lower = np.minimum(np.maximum(self.lower, point.wbar - trust), self.upper)
        upper = np.maximum(np.minimum(self.upper, point.wbar + trust), lower)
        parts.fields["input_lower"] = lower
        parts.fields["input_upper"] = upper

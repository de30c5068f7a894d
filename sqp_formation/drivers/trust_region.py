"""Trust-region SQP on the true merit: iterate the QPs to convergence."""

import numpy as np

from sqp_formation.drivers.base import Drive, Operations, Tally, TermSetup
from sqp_formation.drivers.strategies import HoldStillRecovery
from sqp_formation.terms import SpeedPolygon, Term, TrustRegion


class TrustRegionSQP:
    """Re-linearise around each accepted QP solution until the largest change of a state
    or input is below ``SQPConfig.tolerance`` or ``max_iterations`` QPs were solved.

    The merit is the true nonlinear cost plus the QP's own slack prices on the true
    violations (``truth.merit``). The linearisation point itself, flown from the measured
    state, is a plan too: an iterate is accepted only if it does not raise the merit above
    the best so far (the QP's model is blind to some true costs: reversing at a crawl
    flips phi by pi in the polar model but changes e . w only). A rejected step halves the
    trust region, an accepted one doubles it again (up to its configured size). The merit
    is that of the plan the robot would fly: the circumscribed speed polygon lets an
    iterate exceed v_max between its tangent points, so iterates are clipped and rolled
    out before they are scored.

    Its terms: input bounds within the trust region, the circumscribed speed polygon (exact
    at the fixed point) with the forward rows at crawling stages.

    Parameters
    ----------
    setup : what the terms are built from
    """

    reroll = True  # the circumscribed polygon: a clipped input moves the states

    def __init__(self, setup: TermSetup):
        sqp = setup.config.sqp
        self.setup = setup
        self.recovery = HoldStillRecovery()
        self.max_iterations = sqp.max_iterations
        self.tolerance = sqp.tolerance
        self.hold_check = None

    def terms(self) -> list[Term]:
        """The terms of this driver's subproblems, in QP order."""
        setup = self.setup
        mpc, sqp = setup.config.mpc, setup.config.sqp
        # half-width: trust_region times the input range (the bounds are symmetric)
        radius = sqp.trust_region * 2.0 * setup.upper[0]
        bounds = TrustRegion(setup.lower, setup.upper, radius)
        speed = SpeedPolygon(mpc.v_max, outer=True, crawl="forward")
        return setup.common_terms(bounds, [speed])

    def drive(
        self, ops: Operations, state: np.ndarray, gathered, xbar: np.ndarray, wbar: np.ndarray
    ) -> Drive:
        """Iterate from (xbar, wbar); fly the best accepted iterate, else the start.

        Parameters
        ----------
        ops : the controller (``Operations``)
        state : (nx,) measured state
        gathered : the step's ``problem.StepInputs``
        xbar, wbar : the shifted plan's states (N+1, nx) and internal inputs (N, nu)
        """
        tally = Tally()
        warm = ops.warm_start(xbar, wbar)
        budget, scale, recovered = self.max_iterations, 1.0, False
        start, merit = None, np.inf
        solution = last_usable = None
        status = None
        while tally.sqp_iterations < budget:
            sub = ops.convexify(state, xbar, wbar, gathered, trust_scale=scale)
            if start is None:
                start = ops.flown(state, wbar, reroll=True)
                merit = ops.merit(*start, gathered, sub)
            result = tally.solve(ops, sub, state, warm)
            status = result.status
            if not status.usable:
                if last_usable is None and self.recovery.applies(ops, recovered):
                    recovered, budget = True, budget + 1  # holding still is the plan to beat
                    xbar, wbar, warm = self.recovery.restart(ops, state)
                    start, merit = None, np.inf
                    continue
                break
            X, W = ops.iterate(result)
            W, X = ops.clip(W, X, reroll=True)
            value = ops.merit(X, W, gathered, sub)
            last_usable = result
            # a tie is accepted: at a fixed point the QP returns the plan it started from,
            # and rejecting that would halve the trust region ten times
            if value > merit + 1e-9 * max(1.0, abs(merit)):
                scale *= 0.5
                if scale < 1e-3:
                    break
                continue
            merit = min(merit, value)
            scale = min(1.0, 2.0 * scale)
            solution = result
            if tally.sqp_iterations >= budget:  # the last QP allowed: no convergence test
                xbar, wbar = X, W
                break
            change = max(float(np.max(np.abs(W - wbar))), float(np.max(np.abs(X - xbar))))
            xbar, wbar = X, W
            warm = (result.x, result.y)
            if change < self.tolerance:
                break
        if solution is None and last_usable is not None:
            solution = last_usable  # no iterate beat the linearisation point: fly that
            xbar, wbar = start
        if solution is None:
            return Drive.of(tally, None, None, None, status, False)
        inputs, states = ops.clip(wbar, xbar.copy(), reroll=self.reroll)
        return Drive.of(tally, solution, states, inputs, solution.status, recovered)

"""Real-time iteration: one QP per control step around the shifted plan."""

import numpy as np

from sqp_formation.drivers.base import Drive, Operations, Tally, TermSetup
from sqp_formation.drivers.strategies import HoldCheck, HoldStillRecovery, NoHoldCheck
from sqp_formation.terms import InputBounds, RestDamping, SpeedPolygon, Term


class RealTimeIteration:
    """One QP per step (Diehl's real-time iteration), linearised around the previous plan
    shifted one step; a failed QP gets one recovery restart.

    Its terms: the plain input bounds, the inscribed speed polygon (a plan never exceeds
    v_max), with ``SQPConfig.crawl_cone`` the crawl cone, and with
    ``SQPConfig.rest_damping`` > 0 the rest damping (polar robot). With
    ``SQPConfig.hold_check`` (polar robot) an erratic shifted plan is compared with
    holding still first.

    Parameters
    ----------
    setup : what the terms are built from
    """

    reroll = False  # the inscribed polygon: clipping only trims the solver's tolerance

    def __init__(self, setup: TermSetup):
        sqp, mpc = setup.config.sqp, setup.config.mpc
        self.setup = setup
        self.recovery = HoldStillRecovery()
        self.hold_check = (
            HoldCheck(sqp.hold_check_turn, mpc.speed_floor, sqp.hold_check_radius)
            if sqp.hold_check and setup.polar
            else NoHoldCheck()
        )

    def terms(self) -> list[Term]:
        """The terms of this driver's subproblems, in QP order."""
        setup = self.setup
        sqp, mpc = setup.config.sqp, setup.config.mpc
        polar: list[Term] = []
        if sqp.rest_damping > 0:
            polar.append(RestDamping(sqp.rest_damping, mpc.horizon))
        polar.append(SpeedPolygon(mpc.v_max, outer=False, crawl="cone" if sqp.crawl_cone else None))
        return setup.common_terms(InputBounds(setup.lower, setup.upper), polar)

    def drive(
        self, ops: Operations, state: np.ndarray, gathered, xbar: np.ndarray, wbar: np.ndarray
    ) -> Drive:
        """Solve the step's QP (and, if it fails, the recovery's) from (xbar, wbar).

        Parameters
        ----------
        ops : the controller (``Operations``)
        state : (nx,) measured state
        gathered : the step's ``problem.StepInputs``
        xbar, wbar : the shifted plan's states (N+1, nx) and internal inputs (N, nu)
        """
        tally = Tally()
        warm = ops.warm_start(xbar, wbar)
        xbar, wbar, warm, sub = self.hold_check.start(ops, state, gathered, xbar, wbar, warm)
        if sub is None:
            sub = ops.convexify(state, xbar, wbar, gathered)
        result = tally.solve(ops, sub, state, warm)
        recovered = False
        if not result.status.usable and self.recovery.applies(ops, recovered):
            recovered = True
            xbar, wbar, warm = self.recovery.restart(ops, state)
            result = tally.solve(ops, ops.convexify(state, xbar, wbar, gathered), state, warm)
        if not result.status.usable:
            return Drive.of(tally, None, None, None, result.status, False)
        X, W = ops.iterate(result)
        inputs, states = ops.clip(W, X.copy(), reroll=self.reroll)
        return Drive.of(tally, result, states, inputs, result.status, recovered)

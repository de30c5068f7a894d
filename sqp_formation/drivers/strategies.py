"""Named strategies a driver uses around its iteration: recovery and the hold check."""

import numpy as np

from sqp_formation.drivers.base import Operations


class HoldStillRecovery:
    """When the QP around the shifted plan fails: linearise once more around holding
    still at the measured state, from a cold start.

    The shifted plan may sit where its own linearisation is infeasible (e.g. inside a gap
    another robot claims); holding still is a point whose half-planes the robot meets.
    Once per step, and only when there is a plan to have shifted.
    """

    def applies(self, ops: Operations, recovered: bool) -> bool:
        """Whether to restart now: not ``recovered`` yet this step and ``ops`` has a plan."""
        return not recovered and ops.has_plan

    def restart(self, ops: Operations, state: np.ndarray):
        """(xbar, wbar, warm) of holding still at ``state``, from ``ops``."""
        xbar, wbar = ops.start_point(state, hold=True)
        return xbar, wbar, ops.warm_start(xbar, wbar, cold=True)


class NoHoldCheck:
    """Linearise around the shifted plan as it is.

    Attributes
    ----------
    restarts : steps linearised around holding still (always 0)
    """

    restarts = 0

    def start(self, ops: Operations, state, gathered, xbar, wbar, warm):
        """Where the step's first QP linearises and starts from.

        Parameters
        ----------
        ops : the controller
        state : (nx,) measured state
        gathered : the step's ``problem.StepInputs``
        xbar, wbar : the shifted plan's states and internal inputs
        warm : the warm start for them

        Returns
        -------
        (xbar, wbar, warm, the subproblem already linearised there or None)
        """
        return xbar, wbar, warm, None


class HoldCheck(NoHoldCheck):
    """Linearise around holding still when the shifted plan is erratic and holding still
    has the lower true merit (``SQPConfig.hold_check``).

    A plan is erratic when its direction of motion turns by more than ``turn`` rad between
    two consecutive stages both faster than the speed floor. The Gauss–Newton phi terms
    around such a plan charge a stop with that plan's phi changes, which the true cost
    does not, so the QP plans as erratically again; the merit test catches it. That is a
    robot turning on the spot at, or circling, its goal; farther than ``radius`` from the
    goal the check is skipped, as holding still there can be a local minimum the robot
    never leaves (a robot at a formation's centre whose goal is behind it).

    Parameters
    ----------
    turn : largest turn (rad) between consecutive fast stages of a smooth plan
    speed_floor : m/s
    radius : distance to the goal (m) within which the check applies
    """

    def __init__(self, turn: float, speed_floor: float, radius: float = np.inf):
        self.turn, self.speed_floor, self.radius = turn, speed_floor, radius
        self.restarts = 0  # steps linearised around holding still

    def erratic(self, w: np.ndarray) -> bool:
        """Whether internal inputs ``w`` (N, nu) turn by more than ``turn`` between fast
        stages."""
        a, b = w[:, 0], w[:, 1]
        fast = np.hypot(a, b) > self.speed_floor
        both = fast[1:] & fast[:-1]
        if not both.any():
            return False
        # the angle between consecutive velocities, without arctan2 of each
        cross = a[:-1] * b[1:] - b[:-1] * a[1:]
        dot = a[:-1] * a[1:] + b[:-1] * b[1:]
        return bool(np.any(np.abs(np.arctan2(cross, dot))[both] > self.turn))

    def start(self, ops: Operations, state, gathered, xbar, wbar, warm):
        """Holding still instead of the shifted plan when that is erratic and holding
        still has the lower merit."""
        goal = ops.goal
        far = np.hypot(state[0] - goal[0], state[1] - goal[1]) > self.radius
        if far or not self.erratic(wbar):
            return xbar, wbar, warm, None
        pending = ops.convexify(state, xbar, wbar, gathered)
        X0, W0 = ops.flown(state, wbar, reroll=False)
        xh, wh = ops.start_point(state, hold=True)
        shifted = ops.merit(X0, W0, gathered, pending)
        if ops.merit(xh, wh, gathered, pending) < shifted:
            self.restarts += 1  # holding still beats the shifted plan: start from there
            return xh, wh, ops.warm_start(xh, wh, cold=True), None
        return xbar, wbar, warm, pending

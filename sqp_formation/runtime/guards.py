"""Two rules of the agent that engage only in a detected trap of unsynchronised robots.

In lockstep every robot plans from the others' plans of the same step, and two behaviours of
the controllers are robust there that are fragile under asynchrony (``docs/runtime.md``):

* **Mirrored formation** (``MirrorGuard``). The formation cost (eq. 4.14) holds distances
  only, so every formation has a mirror image of equal cost. From an ambiguous start
  (``pentagon``: robot 4 starts 0.15 m ahead of the 2-3 edge it must lead) unsynchronised
  robots can form the mirror image, and then the formation distances hold a robot on the
  wrong side of an edge, its goal beyond it: it never reaches. The guard compares the
  orientation of each triangle of me and two of my formation neighbours with the
  triangle of our goals; while a triangle whose distances have formed is mirrored, my
  formation terms are released (the controller tracks its goal alone, and the goals form
  the right-handed formation), and restored once every triangle has the goals' turn.
* **Livelock in a passage** (``LivelockYield``). Two robots facing each other in a gap that
  fits one can both hold their ground (``narrow_passage``: both jitter at +-omega_max for
  60 s): the give-way price tips the balance in lockstep, not when the robots step at
  different times. When I make no progress to my goal for ``window`` s while a robot that
  is not a formation neighbour is close ahead of me, and mine is the higher id, I give
  way: my goal becomes a point of my own recent path ``retreat`` m back (known to be free),
  until that robot has passed me (it is behind me along my way, or far), or ``timeout``.

Both only read positions (mine measured, the neighbours' from their latest plans) and
change the controller's goal or formation neighbours through ``set_goal`` and
``set_formation``; lockstep runs (``sims.simulator``) do not use them.
"""

from collections import deque
from collections.abc import Mapping

import numpy as np


def _cross(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


class MirrorGuard:
    """Release my formation terms while a formed triangle of mine is the mirror image.

    Parameters
    ----------
    robot : my id
    goals : robot id -> goal position (2,) of every robot of the formation (m)
    neighbours : my formation neighbours, id -> desired distance (m)
    formed : a pair's distances count as formed within this fraction of the desired ones
    turn : a triangle is mirrored (or right) when its signed area has the other (or the
        same) sign as its goals' and at least this fraction of their magnitude
    """

    def __init__(
        self,
        robot: int,
        goals: Mapping[int, np.ndarray],
        neighbours: Mapping[int, float],
        formed: float = 0.25,
        turn: float = 0.3,
    ):
        self.robot = int(robot)
        self.neighbours = {int(j): float(d) for j, d in neighbours.items()}
        self.formed, self.turn = float(formed), float(turn)
        g = {int(j): np.asarray(p, dtype=float)[:2] for j, p in goals.items()}
        mine = g[self.robot]
        ids = sorted(j for j in self.neighbours if j in g)
        self.triangles: list[tuple[int, int, float]] = []  # j, m, goal area
        for a, j in enumerate(ids):
            for m in ids[a + 1 :]:
                area = _cross(g[j] - mine, g[m] - mine)
                scale = self.neighbours[j] * self.neighbours[m]
                if abs(area) > 0.1 * scale:  # skip (nearly) collinear goals
                    self.triangles.append((j, m, area))
        self.released = False
        self.releases = 0

    def update(self, me: np.ndarray, positions: Mapping[int, np.ndarray]) -> bool:
        """Whether my formation terms are to be released now.

        Parameters
        ----------
        me : my position (2,) (m)
        positions : neighbour id -> its position (2,) (m), the ones heard
        """
        me = np.asarray(me, dtype=float)[:2]
        mirrored = right = 0
        for j, m, goal_area in self.triangles:
            if j not in positions or m not in positions:
                continue
            pj, pm = np.asarray(positions[j])[:2] - me, np.asarray(positions[m])[:2] - me
            area = _cross(pj, pm)
            strong = abs(area) >= self.turn * abs(goal_area)
            if not strong:
                continue
            if area * goal_area > 0:
                right += 1
                continue
            dj, dm = self.neighbours[j], self.neighbours[m]
            if (
                abs(np.hypot(*pj) - dj) <= self.formed * dj
                and abs(np.hypot(*pm) - dm) <= self.formed * dm
            ):
                mirrored += 1
        if not self.released and mirrored > right:
            self.released = True
            self.releases += 1
        elif self.released and right > mirrored:
            self.released = False
        return self.released


class LivelockYield:
    """Give way (back off along my own path) in a detected livelock with a lower id.

    Parameters
    ----------
    robot : my id
    goal : my goal position (2,) (m)
    period : control period (s)
    near : a robot within this distance (m) ahead of me can block me
    window : no progress for this long (s) is a stall
    progress : progress to my goal (m) over ``window`` below this is none
    retreat : how far back along my path (m) I retreat
    clear : a blocking robot this far away (m) has passed
    timeout : the longest I give way (s)
    tolerance : within this distance of my goal (m) I am not stalled
    ignore : ids that never count as blocking (my formation neighbours)
    """

    def __init__(
        self,
        robot: int,
        goal: np.ndarray,
        period: float,
        near: float = 1.5,
        window: float = 4.0,
        progress: float = 0.25,
        retreat: float = 1.5,
        clear: float = 3.0,
        timeout: float = 15.0,
        tolerance: float = 0.3,
        ignore: frozenset[int] = frozenset(),
    ):
        self.robot = int(robot)
        self.goal = np.asarray(goal, dtype=float)[:2]
        self.period = float(period)
        self.near, self.progress, self.retreat = float(near), float(progress), float(retreat)
        self.clear, self.timeout, self.tolerance = float(clear), float(timeout), float(tolerance)
        self.ignore = frozenset(int(j) for j in ignore)
        self._steps = max(round(window / period), 1)
        self._distances: deque[float] = deque(maxlen=self._steps + 1)
        self._path: deque[np.ndarray] = deque(maxlen=round(60.0 / period))
        self.yielding_to: int | None = None
        self.target: np.ndarray | None = None
        self._since = 0.0
        self.yields = 0

    def _blocker(self, me: np.ndarray, positions: Mapping[int, np.ndarray]) -> int | None:
        """The lowest id closer than ``near`` ahead of me (towards my goal), or None."""
        way = self.goal - me
        for j in sorted(positions):
            if j in self.ignore or j == self.robot:
                continue
            d = np.asarray(positions[j], dtype=float)[:2] - me
            if np.hypot(*d) < self.near and float(d @ way) > 0:
                return j
        return None

    def update(self, t: float, me: np.ndarray, positions: Mapping[int, np.ndarray]):
        """The goal position to track now: a retreat point while giving way, else None
        (my own goal).

        Parameters
        ----------
        t : my clock (s)
        me : my position (2,) (m)
        positions : neighbour id -> its position (2,) (m), the ones heard
        """
        me = np.asarray(me, dtype=float)[:2]
        if self.yielding_to is not None:
            j = self.yielding_to
            p = positions.get(j)
            passed = p is None or np.hypot(*(np.asarray(p)[:2] - me)) > self.clear
            if p is not None and not passed:
                passed = float((np.asarray(p)[:2] - me) @ (self.goal - me)) < 0
            if passed or t - self._since > self.timeout:
                self.yielding_to, self.target = None, None
                self._distances.clear()
            return self.target
        self._path.append(me.copy())
        distance = float(np.hypot(*(self.goal - me)))
        self._distances.append(distance)
        if distance <= self.tolerance or len(self._distances) <= self._steps:
            return None
        if self._distances[0] - distance >= self.progress:
            return None
        j = self._blocker(me, positions)
        if j is None or j > self.robot:
            return None
        # back along my own path: the latest point at least ``retreat`` from here
        target = self._path[0]
        for p in reversed(self._path):
            if np.hypot(*(p - me)) >= self.retreat:
                target = p
                break
        self.yielding_to, self.target, self._since = j, target.copy(), t
        self.yields += 1
        return self.target

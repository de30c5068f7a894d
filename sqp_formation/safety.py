"""Safety layer on the applied command: its first step kept in the buffered Voronoi cell.

Every robot within reach of me in one period (both of us at v_max) adds the half-plane of
its buffered Voronoi cell boundary, n . p <= n . (p_i + p_j) / 2 - r_safety with
n = (p_j - p_i) / ||p_j - p_i||, taken from our positions at this step. If the applied
command's next position p_i + dt w_0 leaves that cell, it is replaced by the cell's point
nearest to it (``bvc.project_into``), scaled back towards p_i to at most v_max dt
(the cell is convex and holds p_i, so the scaled point stays in it). The robot's plan is
rolled out again from the new first input, so the message it shares says where the
applied command takes it.

Deadlock resolution (the right-hand rule of the BVC papers). A robot in a corner of its
cell with its planned step pointing out of that corner is projected onto its own position
and, with every neighbour doing the same, can stand still for good (BVC's known deadlock;
docs/safety.md has a measured case: two robots exactly 2 r_safety apart, each with a
parked neighbour whose biased boundary also passes through it). So when the
planned speed is at least ``moving`` v_max and the projection keeps at most ``pinned`` of
it (the robot is pinned), the layer flies ``right_hand_step`` instead: the planned
direction turned clockwise in steps of 10 degrees, at the planned speed, until the cell
lets a step of at least half of it through (each try is ``safe_step``, so it is the cell's
nearest point, scaled back to v_max dt). Against one face that slides me along it to my
right; in a corner, along the first of its edges met turning right. Two robots pinned on
their common face both turn right, so they slide past each other in one sense (the
bias's), not into each other. The layer does not know the goal: a planned speed of at
least ``moving`` v_max stands for "not there yet". The resolution only picks another
point of the same cell within v_max dt of me, so the guarantee below holds with it
unchanged: it asks nothing of a step but that it ends in my buffered cell. Between walls
turning right does not help: in a gap that fits one robot at a time two robots pin each
other, and the right-hand rule livelocks between the wall and the other robot. So a pinned
robot with an obstacle within reach and a robot of lower id near gives way instead: it
backs away from the nearest such robot at the planned speed (``_give_way``, again a point
of the cell), and the robot of lower id passes. It goes on backing away from that robot
at every step while both it and a wall are within reach, whether or not its plan is cut:
under noise a robot waiting at a gap's exit is pinned at some steps only, and its plan
takes it back to the gap at the others.

Guarantee (the BVC argument of Zhou et al. 2017). Assume (a) synchronous steps, (b) no
process noise, (c) every robot runs this layer, and (d) each robot knows each neighbour's
position at the current step exactly: the sample at index 1 of the plan it sent at the
previous step, which with (a), (b) and the re-rolled plan is exactly where that neighbour
is now. With the layer every sharing policy shares index 1 (``SharingPolicy.next_step``:
``position`` then shares indices 0 and 1, ``uniform`` with stride 3 shares 0, 1, 3, 6,
...). Then two robots at least 2 r_safety apart now are at least 2 r_safety apart after
the step: each next position lies in its own buffered half of one common line through the
midpoint of the two current positions (the bisector, or the same line rotated for both by
the right-hand bias), and the two buffered halves are 2 r_safety apart. The guarantee is at
the sample times (the thesis's constraint too), for pairs within reach; pairs out of reach
cannot close a gap of 2 v_max dt + 2 r_safety in one step.

Sliding lines (``safety_slide``). The argument needs one common line per pair, not the
bisector: any line both robots compute alike, with both current positions at least
r_safety on their own side of it, keeps the pair apart and leaves standing still feasible.
With ``slide`` the line keeps the bisector's normal and slides along it just far enough
that both robots' shared positions at the next step (their plans sent at the previous
step, so both know both) are on their sides, where some such line exists; it stays the
bisector where both already fit or cannot both fit. Both can still stand still.
Each figure of the partner's computation is the exact negation of mine (``_slid``), so the
two lines coincide. Where a position is not known exactly (a margin) or no plan sample
at the next step was shared, the line stays the bisector. The cell then moves with where
the pair is heading: a robot may close up behind a neighbour that moves away, as far as
their plans said.

Obstacles. The cell also holds, for each obstacle whose keep-out circle (radius +
r_safety, centred where the obstacle will be at the next step) is within one step of me,
that circle's tangent facing me, or the line through me where I am already inside it
(``obstacle_halfplanes``). So the layered step never enters a keep-out zone it starts
outside of, nor goes deeper into one it starts in (the projection alone pushed robots into
the walls' keep-out); standing still stays in the cell, so the guarantee above holds
unchanged. The price is liveness: two robots that meet in a gap between walls can pin each
other there (docs/safety.md measures it).

Before anyone has been heard (the first step of a synchronous run, where no message has
been sent yet) nothing is known of the neighbours, so the layer stands still for that one
step (the runtime's agents listen before their first step for the same reason); its plan,
re-rolled from rest, tells the others exactly where it is. From then on (d) holds.

Where (d) fails (a missing or late message, or a policy without index 1 sent by a robot
without the layer) the neighbour's position now is bounded instead: within v_max dt per
step of its latest sample before now and, if its plan has a later sample, of that one
too. The half-plane is taken against the centre of the smallest circle holding that
region, moved towards me by its radius (``lens_bound``; with only positions shared that is
the last known position and v_max dt per step of age). Conservative, but no longer the guarantee,
as with noise, where the measured positions differ from the shared ones by the noise.
"""

from bisect import bisect_right

import numpy as np

from linearize import circle_halfplanes
from sqp_formation.bvc import project_into
from sqp_formation.messages import PlanMessage, layout_groups, sample_positions, shared_batch


def buffered_cell(
    position: np.ndarray,
    neighbours: np.ndarray,
    margin: np.ndarray,
    safety_radius: float,
    bias: float = 0.0,
    slide: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Half-planes ``normals @ p <= offsets`` of my buffered Voronoi cell.

    Each boundary is a line through the midpoint of p_i and p_j; with ``bias`` its normal
    is rotated counter-clockwise by that angle (both robots of a pair rotate the same
    line: each passes the other on its right, as the QP's buffered rows do), but never so
    far that the line comes closer than r_safety to either robot's current position:
    (d / 2) cos(bias) >= r_safety, d = ||p_j - p_i||, so standing still stays feasible.

    Parameters
    ----------
    position : (2,) my position p_i (m)
    neighbours : (C, 2) the neighbours' positions p_j at the same time (m)
    margin : (C,) extra buffer per neighbour (m): 0 when p_j is known exactly
    safety_radius : r_safety (m)
    bias : rotation of every boundary (rad), |bias| < pi / 2
    slide : (my shared positions at this step and the next (2,) each, the neighbours' at
        the next step (C, 2), NaN where unknown), or None. Where a neighbour's margin is
        0, both are known and both planned steps fit on their sides of some line with this
        normal, the bisector slides along the normal just far enough that they do (not at
        all if they already fit): ``n . p_i + r + m_i <= line <= n . p_j - r - m_j``, m
        the planned move towards the other, p the shared positions. Both robots can then
        also stand still, and the partner computes exactly the negated figures, so both
        keep the same line

    Returns
    -------
    normals, offsets : (C', 2), (C',) for the neighbours not at my position
    """
    gap = neighbours - position
    dist = np.hypot(gap[:, 0], gap[:, 1])
    keep = dist > 1e-9
    if not keep.all():  # (all kept is the rule: skip the copies then)
        dist, gap, neighbours, margin = dist[keep], gap[keep], neighbours[keep], margin[keep]
        if slide is not None:
            slide = (slide[0], slide[1], slide[2][keep])
    normals = gap / dist[:, None]
    if bias:
        # the largest rotation up to |bias| that keeps both robots r_safety from the line
        limit = np.arccos(np.minimum(1.0, 2.0 * safety_radius / dist))
        angle = np.sign(bias) * np.minimum(abs(bias), limit)
        c, s = np.cos(angle), np.sin(angle)
        nx, ny = normals[:, 0], normals[:, 1]
        rotated = np.empty(normals.shape)
        np.subtract(c * nx, s * ny, out=rotated[:, 0])
        np.add(s * nx, c * ny, out=rotated[:, 1])
        normals = rotated
    midpoints = 0.5 * (position + neighbours)
    line = np.einsum("ij,ij->i", normals, midpoints)
    if slide is not None:
        line = _slid(line, normals, neighbours, margin, slide, safety_radius)
    offsets = line - safety_radius - margin
    return normals, offsets


def _dot(n: np.ndarray, p: np.ndarray) -> np.ndarray:
    """n_0 p_0 + n_1 p_1 row by row, in this order (the partner's is its exact negation)."""
    return n[:, 0] * p[..., 0] + n[:, 1] * p[..., 1]


def _slid(line, normals, neighbours, margin, shared, r):
    """``buffered_cell``'s lines slid just far enough that both robots' planned next
    positions are on their sides, where that is possible. ``shared`` = (my shared position
    now (2,), next (2,), the neighbours' next (C, 2)): only what both robots of a pair
    know, so both take the same decisions."""
    mine_now, mine_next, theirs_next = shared
    here, there = _dot(normals, mine_now), _dot(normals, neighbours)
    # how far each plan moves towards the other along the normal (0 if away)
    mine = np.maximum(_dot(normals, mine_next) - here, 0.0)
    theirs = np.maximum(there - _dot(normals, theirs_next), 0.0)
    lo = here + r + mine  # my planned step fits on my side
    hi = there - r - theirs  # and the neighbour's on its side
    usable = (margin == 0.0) & (lo <= hi)  # False where a next position is unknown (NaN)
    return np.where(usable, np.minimum(np.maximum(line, lo), hi), line)


def safe_step(
    position: np.ndarray,
    velocity: np.ndarray,
    normals: np.ndarray,
    offsets: np.ndarray,
    dt: float,
    v_max: float,
) -> np.ndarray:
    """The velocity (2,) whose step ``dt`` stays in the cell: ``velocity`` itself when its
    next position ``position + dt velocity`` is in it, else the projection's, at most
    ``v_max`` (m/s).

    Parameters
    ----------
    position : (2,) my position (m)
    velocity : (2,) the planned world velocity (m/s)
    normals, offsets : the cell (``buffered_cell``)
    dt : the period (s)
    v_max : speed bound (m/s)
    """
    target = position + dt * velocity
    if normals.shape[0] == 0 or np.all(normals @ target <= offsets):
        return velocity
    return _projected_steps(position, target[None], normals, offsets, dt, v_max)[0]


def _projected_steps(position, targets, normals, offsets, dt: float, v_max: float):
    """The velocities (G, 2) of the steps from ``position`` to ``targets`` (G, 2) projected
    into the cell, each scaled back to at most v_max dt.

    ``bvc.project_into``: a cell of more than ``bvc.DIRECT_FACES`` faces through the faces
    and vertices near ``position`` where I am in my cell, else near another point of it
    (I am outside it under noise, or with a neighbour closer than 2 r_safety); where the
    cell is empty, every target goes to the point that violates the faces least.
    """
    moves = project_into(targets, normals, offsets, position)
    return _scaled_back(moves - position, dt, v_max)


def _scaled_back(move: np.ndarray, dt: float, v_max: float) -> np.ndarray:
    """The velocities (G, 2) of the steps ``move`` (G, 2), each at most v_max dt long."""
    length = np.hypot(move[:, 0], move[:, 1])
    reach = v_max * dt
    far = length > reach
    if far.any():
        move[far] *= (reach / length[far])[:, None]
    return move / dt


def right_hand_step(
    position: np.ndarray,
    velocity: np.ndarray,
    normals: np.ndarray,
    offsets: np.ndarray,
    dt: float,
    v_max: float,
    least: float = 0.5,
    turns: int = 36,
) -> np.ndarray:
    """The right-hand rule: the velocity (2,) of a step kept in the cell in the first
    direction, turning clockwise from ``velocity``'s, in which the cell keeps at least
    ``least`` of the planned speed (else the longest such step), at most v_max (m/s).

    Each candidate is ``safe_step`` of the planned speed (at most v_max) in a direction
    turned clockwise by a multiple of 2 pi / ``turns`` from ``velocity``'s: a point of the
    cell within v_max dt of me, so any of them keeps the cell's guarantee. All candidates
    are computed at once (``_safe_steps``, the same arithmetic as ``safe_step`` candidate
    by candidate), then the first that keeps enough is taken.

    Parameters
    ----------
    position : (2,) my position (m)
    velocity : (2,) the planned world velocity (m/s), nonzero
    normals, offsets : the cell (``buffered_cell``)
    dt : the period (s)
    v_max : speed bound (m/s)
    least : the fraction of the planned speed a step must keep to be taken at once
    turns : directions tried over the full turn
    """
    speed = min(float(np.hypot(velocity[0], velocity[1])), v_max)
    heading = np.arctan2(velocity[1], velocity[0]) - 2.0 * np.pi * np.arange(turns) / turns
    tries = np.empty((turns, 2))
    np.cos(heading, out=tries[:, 0])
    np.sin(heading, out=tries[:, 1])
    tries *= speed
    steps = _safe_steps(position, tries, normals, offsets, dt, v_max)
    lengths = np.hypot(steps[:, 0], steps[:, 1])
    enough = lengths >= least * speed
    if enough.any():  # the first direction, turning right, that keeps enough
        return steps[enough.argmax()].copy()
    longest = int(lengths.argmax())  # else the first of the longest steps, if any moves
    return steps[longest].copy() if lengths[longest] > 0.0 else np.zeros(2)


def _safe_steps(
    position: np.ndarray,
    velocities: np.ndarray,
    normals: np.ndarray,
    offsets: np.ndarray,
    dt: float,
    v_max: float,
) -> np.ndarray:
    """``safe_step`` of each of ``velocities`` (T, 2) in one cell, stacked: (T, 2).

    numpy's stacked matmul gives each row the bits of the row's own product (a plain 2-D
    product of all rows rounds differently), so every row equals ``safe_step``'s answer
    bit for bit (``tests/test_safety.py`` checks it).
    """
    steps = velocities.copy()
    if normals.shape[0] == 0:
        return steps
    targets = position + dt * velocities
    outside = ~((normals[None] @ targets[:, :, None])[..., 0] <= offsets).all(axis=1)
    if outside.any():
        steps[outside] = _projected_steps(position, targets[outside], normals, offsets, dt, v_max)
    return steps


class SafetyLayer:
    """The safety layer of one robot (``AvoidanceConfig.safety_layer``).

    Parameters
    ----------
    robot_id : my id (my own message is skipped)
    safety_radius : r_safety (m)
    dt : the period (s)
    v_max : speed bound (m/s), mine and every neighbour's
    bias : rotation of the cell's boundaries (rad; ``buffered_cell``)
    resolve : whether a pinned robot flies the right-hand rule (``right_hand_step``), or,
        with an obstacle within reach, gives way to a robot of lower id
    pinned : pinned when the cell keeps at most this fraction of the planned speed
    moving : ... and the planned speed is at least this fraction of v_max
    hold : whether the first step stands still when nobody has been heard yet
    slide : whether the cell's lines slide towards the pair's shared next positions
        (``buffered_cell``'s ``slide``; ``velocity`` needs my last message for it)

    Attributes
    ----------
    interventions : steps whose command the layer changed
    resolutions : steps of those on which the right-hand rule was flown
    """

    def __init__(
        self,
        robot_id: int,
        safety_radius: float,
        dt: float,
        v_max: float,
        bias: float = 0.0,
        resolve: bool = True,
        pinned: float = 0.1,
        moving: float = 0.05,
        hold: bool = True,
        slide: bool = False,
    ):
        self.robot_id = int(robot_id)
        self.resolve, self.pinned, self.moving = bool(resolve), float(pinned), float(moving)
        self.hold = bool(hold)
        self.slide = bool(slide)
        self.bias = float(bias)
        self.safety_radius, self.dt, self.v_max = float(safety_radius), float(dt), float(v_max)
        self.reach = 2.0 * self.v_max * self.dt + 2.0 * self.safety_radius
        self.reset()

    @classmethod
    def from_config(cls, config, robot_id: int) -> "SafetyLayer | None":
        """The layer ``config`` asks for, or None where it is off
        (``AvoidanceConfig.layered``).

        Parameters
        ----------
        config : the ``ControllerConfig`` (``avoidance``, ``robot.safety_radius``, ``mpc``)
        robot_id : my id
        """
        avoidance, mpc = config.avoidance, config.mpc
        if not avoidance.layered:
            return None
        return cls(
            robot_id,
            config.robot_keep_out,
            mpc.dt,
            mpc.v_max,
            avoidance.right_hand_bias,
            resolve=avoidance.safety_resolve,
            # no neighbour slots: a robot alone (a scenario of one robot sets 0), nobody to wait for
            hold=avoidance.safety_hold and avoidance.max_neighbours > 0,
            slide=avoidance.safety_slide,
        )

    def reset(self) -> None:
        """Start again: the next ``velocity`` is a first step (the hold applies), and the
        counts are zero."""
        self._started = False  # whether velocity() has been asked since the reset
        self._yielding: int | None = None  # the robot I give way to, until it is out of reach
        self.interventions = self.resolutions = 0

    def neighbours(self, messages, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The senders' positions (C, 2) at my step ``k``, their margins (C,) (m) and their
        shared positions at k + 1 (C, 2), NaN where no sample is at k + 1.

        A message sent at step s with sample index k - s holds that position exactly
        (margin 0). Otherwise the position at k is within v_max dt per step of its latest
        sample before k, and, when the plan has a later sample, within v_max dt per step
        of that one too (a plan moves at most v_max dt per step): the centre and radius of
        the smallest circle around both disks' intersection (``lens_bound``) are used. With
        no later sample (``position`` sharing) that is the latest sample, with margin v_max
        dt per step of its age.

        Parameters
        ----------
        messages : the ``PlanMessage`` objects received this step (mine is skipped)
        k : my control step
        """
        return self._gather(messages, k)[:3]

    def _gather(self, messages, k: int):
        """``neighbours`` and the senders' ids (C,)."""
        step = self.v_max * self.dt
        batch = shared_batch(messages)
        if batch is not None and batch.position_samples is not None:  # one policy, one step
            others = batch.senders != self.robot_id
            if others.any():
                head = batch[int(np.argmax(others))]
                return _group_positions(
                    head, batch.position_samples[others], batch.senders[others], k, step
                )
        group = [m for m in messages if m.sender != self.robot_id]
        if not group:
            return np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros(0, dtype=int)
        groups = layout_groups(group)
        if len(groups) == 1:  # the usual case: one policy, all sent at the same step
            return _group_positions(group[0], *_stacked(group), k, step)
        parts = [
            _group_positions(group[rows[0]], *_stacked([group[c] for c in rows]), k, step)
            for rows in groups
        ]
        return tuple(np.concatenate(column) for column in zip(*parts, strict=True))

    def velocity(
        self,
        position: np.ndarray,
        velocity: np.ndarray,
        messages,
        k: int,
        mine: PlanMessage | None = None,
        obstacles: tuple[np.ndarray, np.ndarray] | None = None,
    ):
        """The world velocity (2,) to fly now: ``velocity`` kept in my buffered cell
        against the neighbours within reach, and outside the obstacles' keep-out zones.

        Parameters
        ----------
        position : (2,) my measured position (m)
        velocity : (2,) the planned world velocity (m/s)
        messages : the messages received this step
        k : my control step
        mine : the message I sent last (its next position slides the lines, ``slide``)
        obstacles : (centres (K, 2) where the obstacles will be at the next step, keep-out
            radii (K,): radius + r_safety) (m), or None (``obstacle_halfplanes``)
        """
        others, margin, nexts, senders = self._gather(messages, k)
        first, self._started = not self._started, True
        if others.shape[0] == 0 and first and self.hold and velocity.any():
            self.interventions += 1  # nobody known yet: stand still this once
            return np.zeros_like(velocity)
        gap = others - position
        dist = np.hypot(gap[:, 0], gap[:, 1])
        near = dist <= self.reach + margin
        normals, offsets = _NO_NORMALS, _NO_OFFSETS
        if near.any():
            slide = None
            if self.slide and mine is not None:
                i, age, j = _samples(mine, k)
                if age == 0 and j is not None:
                    slide = (mine.states[i, :2], mine.states[j, :2], nexts[near])
            normals, offsets = buffered_cell(
                position, others[near], margin[near], self.safety_radius, self.bias, slide
            )
        walls = 0
        if obstacles is not None and len(obstacles[1]):
            n_obs, o_obs = obstacle_halfplanes(position, *obstacles, self.v_max * self.dt)
            if offsets.size:
                normals, offsets = np.vstack([normals, n_obs]), np.concatenate([offsets, o_obs])
            else:  # no neighbour's line: the obstacles' arrays as they are (new ones)
                normals, offsets = n_obs, o_obs
            walls = o_obs.size
        if self._yielding is not None:  # still giving way: back off until it is out of reach
            other = np.flatnonzero(near & (senders == self._yielding) & (dist > 1e-9))
            if walls and other.size:
                self.interventions += 1
                speed = float(np.hypot(velocity[0], velocity[1]))
                return _give_way(position, speed, gap[other[0]], normals, offsets, self)
            self._yielding = None
        if not offsets.size:
            return velocity
        safe = safe_step(position, velocity, normals, offsets, self.dt, self.v_max)
        if safe is not velocity:
            self.interventions += 1
            if self.resolve:
                speed = float(np.hypot(velocity[0], velocity[1]))
                kept = float(np.hypot(safe[0], safe[1]))
                if speed >= self.moving * self.v_max and kept <= self.pinned * speed:
                    self.resolutions += 1
                    # a robot of lower id near, not at my position (a direction to back away)
                    lower = near & (senders < self.robot_id) & (dist > 1e-9)
                    if walls and lower.any():  # and an obstacle within reach: I give way
                        nearest = int(np.argmin(np.where(lower, dist, np.inf)))
                        self._yielding = int(senders[nearest])
                        safe = _give_way(position, speed, gap[nearest], normals, offsets, self)
                    else:
                        safe = right_hand_step(
                            position, velocity, normals, offsets, self.dt, self.v_max
                        )
        return safe


_NO_NORMALS = np.zeros((0, 2))  # no line: read-only, shared by every step without one
_NO_NORMALS.setflags(write=False)
_NO_OFFSETS = np.zeros(0)
_NO_OFFSETS.setflags(write=False)


def _give_way(position, speed, gap, normals, offsets, layer) -> np.ndarray:
    """The step straight away from the robot at ``gap`` (2,) from me (nonzero) at
    ``speed``, kept in the cell: the robot of higher id backs out of a gap between walls so
    the other can pass."""
    retreat = -speed * gap / np.hypot(gap[0], gap[1])
    return safe_step(position, retreat, normals, offsets, layer.dt, layer.v_max)


def obstacle_halfplanes(
    position: np.ndarray,
    centres: np.ndarray,
    keep_out: np.ndarray,
    reach: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Half-planes ``normals @ p <= offsets`` that keep a step of at most ``reach`` (m) from
    ``position`` (2,) out of the circles of radius ``keep_out`` (K,) around ``centres``
    (K, 2) (m): the tangent of each circle within reach facing me (eq. 4.11a at my current
    position), so every point of it is outside the circle. Where I am already inside a
    circle the line passes through me instead (I may not go deeper; standing still stays
    feasible).

    Returns
    -------
    normals, offsets : (K', 2), (K',) for the circles within ``reach`` of me
    """
    gap = position - centres
    near = np.hypot(gap[:, 0], gap[:, 1]) - keep_out <= reach
    if not near.any():
        return np.zeros((0, 2)), np.zeros(0)
    tangent = circle_halfplanes(position, centres[near], keep_out[near])  # normal . p >= offset
    floor = np.minimum(tangent.offset, tangent.normal @ position)  # at most where I am
    return -tangent.normal, -floor


def lens_bound(a: np.ndarray, ra: float, b: np.ndarray, rb: float) -> tuple[np.ndarray, np.ndarray]:
    """The smallest circles (centres (C, 2), radii (C,)) holding the intersections of the
    disks of radius ``ra`` around ``a`` (C, 2) and radius ``rb`` around ``b`` (C, 2) (m).

    Where one disk holds the other, it is the smaller one. Else the two boundaries cross
    on a chord at distance x = (d^2 + ra^2 - rb^2) / (2 d) from ``a`` towards ``b``: with
    0 <= x <= d each of the two caps is at most a half disk, whose farthest point from the
    chord's middle is the chord's end (a cap of height ra - x lies within half the chord,
    sqrt(ra^2 - x^2), exactly when x >= 0), so the circle on the chord holds both; with x <
    0 (x > d) more than half of disk a (b) is in the intersection, and that disk is the
    smallest circle. Disks that do not meet (a plan faster than v_max, by rounding) give
    disk a. Radii carry 1e-9 m for rounding.
    """
    gap = b - a
    d = np.hypot(gap[:, 0], gap[:, 1])
    centre, radius = a.copy(), np.full(d.shape, float(ra))
    smaller_b = d + rb <= ra
    centre[smaller_b], radius[smaller_b] = b[smaller_b], rb
    crossing = (d + ra > rb) & ~smaller_b & (d <= ra + rb)
    if crossing.any():
        dc = d[crossing]
        x = (dc * dc + ra * ra - rb * rb) / (2.0 * dc)
        chord = (x >= 0.0) & (x <= dc)
        beyond = x > dc  # more than half of disk b inside: disk b itself
        u = gap[crossing] / dc[:, None]
        half = np.sqrt(np.maximum(ra * ra - x * x, 0.0))
        c = np.where(chord[:, None], a[crossing] + x[:, None] * u, a[crossing])
        c[beyond] = b[crossing][beyond]
        r = np.where(chord, half, ra)
        r[beyond] = rb
        centre[crossing], radius[crossing] = c, r
    return centre, radius + 1e-9


def _later_sample(message, i: int, k: int) -> tuple[int, int] | None:
    """(index, steps after ``k``) of ``message``'s sample after its sample ``i``, if that
    one is after step ``k``; else None."""
    if i + 1 >= message.indices.size:
        return None
    ahead = message.step + int(message.indices[i + 1]) - k
    return (i + 1, ahead) if ahead > 0 else None


def _samples(message, k: int) -> tuple[int, int, int | None]:
    """(index of ``message``'s latest sample at or before step ``k``, that sample's age in
    steps, index of its sample at step k + 1 if it is the next one, else None)."""
    times = [message.step + index for index in message.indices.tolist()]  # increasing
    # the last sample at or before k; the first when none is (its age is then 0)
    i = max(bisect_right(times, k) - 1, 0)
    age = max(k - times[i], 0)
    j = i + 1 if age == 0 and i + 1 < len(times) and times[i + 1] == k + 1 else None
    return i, age, j


def _stacked(group) -> tuple[np.ndarray, np.ndarray]:
    """The positions of every sample (C, K, 2) and the sender ids (C,) of messages sharing
    one layout."""
    return sample_positions(group), np.array([m.sender for m in group])


def _group_positions(head, states: np.ndarray, senders: np.ndarray, k: int, step: float):
    """``SafetyLayer._gather``'s figures for messages sent at the same step with the same
    indices as ``head``, their sample positions ``states`` (C, K, 2) and sender ids
    ``senders`` (C,): positions (C, 2) at my step ``k``, margins (C,), shared positions at
    k + 1 (C, 2, NaN where none) and sender ids (C,); ``step`` is v_max dt (m)."""
    i, age, j = _samples(head, k)
    C = states.shape[0]
    later = _later_sample(head, i, k) if age else None
    if later is None:
        positions, margins = states[:, i], np.full(C, step * age)
    else:
        b, ahead = later
        positions, margins = lens_bound(states[:, i], step * age, states[:, b], step * ahead)
    following = np.full((C, 2), np.nan) if j is None else states[:, j]
    return positions, margins, following, senders


__all__ = [
    "SafetyLayer",
    "buffered_cell",
    "lens_bound",
    "obstacle_halfplanes",
    "right_hand_step",
    "safe_step",
]

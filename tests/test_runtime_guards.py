"""The agent's trap rules (``sqp_formation.runtime.guards``): the mirrored-formation guard and
the livelock give-way, alone and in the asynchronous runs they were made for."""

import numpy as np
import pytest

from sims.scenario import load_scenario
from sims.world import run_virtual
from sqp_formation.runtime.guards import LivelockYield, MirrorGuard

# robot 0 leads, robots 1 and 2 follow 1.5 m apart: the goal triangle turns clockwise
GOALS = {0: np.array([2.0, 0.0]), 1: np.array([0.7, 0.75]), 2: np.array([0.7, -0.75])}
D = {j: float(np.hypot(*(GOALS[0] - GOALS[j]))) for j in (1, 2)}


def test_the_mirror_guard_releases_a_formed_mirror_image_and_restores_the_right_one():
    guard = MirrorGuard(0, GOALS, D)
    assert len(guard.triangles) == 1
    # formed, right-handed: robot 0 ahead of the 1-2 edge
    assert not guard.update(np.array([2.0, 0.0]), {1: GOALS[1], 2: GOALS[2]})
    # formed, mirrored: robot 0 the same distances behind the edge
    behind = np.array([0.7 - 1.3, 0.0])
    assert abs(np.hypot(*(behind - GOALS[1])) - D[1]) < 1e-9
    assert guard.update(behind, {1: GOALS[1], 2: GOALS[2]})
    # on the edge (no turn either way) it stays released; ahead again it is restored
    assert guard.update(np.array([0.7, 0.0]), {1: GOALS[1], 2: GOALS[2]})
    assert not guard.update(np.array([1.9, 0.0]), {1: GOALS[1], 2: GOALS[2]})
    assert guard.releases == 1
    # mirrored but not formed (3 m behind): not a trap, nothing released
    assert not guard.update(np.array([-2.5, 0.0]), {1: GOALS[1], 2: GOALS[2]})
    # a neighbour not heard: the triangle is not judged
    assert not guard.update(behind, {1: GOALS[1]})


def test_the_higher_id_gives_way_along_its_own_path_until_the_other_has_passed():
    dt = 0.2
    rule = LivelockYield(1, np.array([-3.0, 0.0]), dt, near=1.4, window=4.0, retreat=1.5)
    # robot 1 came from x = 3 to x = 0.6 at 0.4 m/s, robot 0 ahead of it, 0.9 m away
    for n, x in enumerate(np.arange(3.0, 0.6, -0.08)):
        assert rule.update(n * dt, np.array([x, 0.0]), {0: np.array([-2.0, 0.0])}) is None
    t = 30 * dt
    me, other = np.array([0.6, 0.0]), np.array([-0.3, 0.05])
    stalled = 0
    target = None
    while target is None and stalled < 100:
        target = rule.update(t + stalled * dt, me, {0: other})
        stalled += 1
    # less than 0.25 m of progress over the last 4 s: about 3.6 s after it stopped
    assert 3.0 <= stalled * dt <= 4.2
    assert target is not None and rule.yielding_to == 0
    # the latest point of my path at least 1.5 m back: x = 0.6 + 1.52
    assert target[0] == pytest.approx(2.12, abs=1e-9) and target[1] == 0.0
    assert rule.yields == 1
    # held while robot 0 is still ahead of me
    assert rule.update(20.0, np.array([1.8, 0.0]), {0: np.array([0.5, 0.0])}) is target
    # it passed me: my own goal again
    assert rule.update(21.0, np.array([2.0, 0.0]), {0: np.array([2.1, 0.6])}) is None
    assert rule.yielding_to is None


def test_the_lower_id_and_a_free_robot_never_give_way():
    dt = 0.2
    low = LivelockYield(0, np.array([3.0, 0.0]), dt, near=1.4)
    assert all(
        low.update(n * dt, np.array([-0.3, 0.0]), {1: np.array([0.6, 0.0])}) is None
        for n in range(100)
    )
    free = LivelockYield(1, np.array([-3.0, 0.0]), dt, near=1.4)
    # stalled, but robot 0 is behind it (not in its way) or far
    assert all(
        free.update(n * dt, np.array([0.6, 0.0]), {0: np.array([1.2, 0.0])}) is None
        for n in range(50)
    )
    assert all(
        free.update(n * dt, np.array([0.6, 0.0]), {0: np.array([-1.5, 0.0])}) is None
        for n in range(50)
    )
    # a formation neighbour is meant to be close: ignored
    mate = LivelockYield(1, np.array([-3.0, 0.0]), dt, near=1.4, ignore=frozenset({0}))
    assert all(
        mate.update(n * dt, np.array([0.6, 0.0]), {0: np.array([-0.3, 0.0])}) is None
        for n in range(50)
    )


def test_async_narrow_passage_seed_7_no_longer_livelocks():
    # without the give-way both robots jittered in the gap for 60 s (mean path 31 m)
    m, _, _ = run_virtual(load_scenario("narrow_passage"), seed=7)
    assert m["reached"] and m["collisions"] == 0
    assert m["give_ways"] >= 1
    assert m["mean_path_length_m"] < 12.0


def test_async_pentagon_seed_0_leaves_the_mirror_image():
    # without the guard the five formed the mirror image and never reached (mean path 16 m)
    m, _, _ = run_virtual(load_scenario("pentagon"), seed=0)
    assert m["reached"] and m["collisions"] == 0
    assert m["formation_releases"] >= 1
    assert m["final_formation_max_error_m"] < 0.05

"""Per-class violations of the true constraints, slack use and multipliers of a run
(``sims.metrics.constraint_metrics``), recomputed independently from what was logged."""

import json
import math
from typing import ClassVar

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sims import metrics
from sims.cli import main
from sims.metrics import constraint_metrics, run_metrics
from sims.run_log import FormationPhase, RunLog
from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation.controller import SQPController


def _percentile95(values: list[float]) -> float:
    """numpy's default (linear) 95th percentile, by hand."""
    v = sorted(values)
    pos = 0.95 * (len(v) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (pos - lo) * (v[hi] - v[lo])


def _recompute(log: RunLog) -> dict[str, list[float]]:
    """Violation (m) of each class at every active robot-step, one robot-step at a time."""
    out = {"obstacle": [], "robot": [], "map": [], "speed": []}
    T1, M = log.states.shape[:2]
    for t in range(T1):
        for i in range(M):
            if log.active is not None and not log.active[t, i]:
                continue
            x, y = log.states[t, i, :2]
            if log.obstacle_radii.size:
                worst = 0.0
                for k, r in enumerate(log.obstacle_radii):
                    cx, cy = log.obstacle_centres[t, k]
                    worst = max(worst, r + log.safety_radius - math.hypot(x - cx, y - cy))
                out["obstacle"].append(worst)
            if M > 1:
                nearest = min(
                    math.hypot(x - log.states[t, j, 0], y - log.states[t, j, 1])
                    for j in range(M)
                    if j != i and (log.active is None or log.active[t, j])
                )
                out["robot"].append(max(0.0, 2 * log.safety_radius - nearest))
            if log.map_bounds is not None:
                (x0, x1), (y0, y1) = log.map_bounds
                out["map"].append(max(0.0, x0 - x, x - x1, y0 - y, y - y1))
            if t < log.commands.shape[0]:
                out["speed"].append(max(0.0, abs(log.commands[t, i, 0]) - log.v_max))
    return out


def _check(metrics: dict, log: RunLog) -> None:
    """``metrics``' per-class max and p95 (mm) are those recomputed from ``log``."""
    expected = _recompute(log)
    for name, values in expected.items():
        entry = metrics["constraints"][name]
        if not values:
            assert entry["violation_max_mm"] is None, name
            continue
        assert entry["violation_max_mm"] == pytest.approx(1e3 * max(values), abs=1e-9), name
        assert entry["violation_p95_mm"] == pytest.approx(1e3 * _percentile95(values), abs=1e-9), (
            name
        )
    worst = max((1e3 * max(v) for n, v in expected.items() if v and n != "speed"), default=0.0)
    assert metrics["worst_violation_mm"] == pytest.approx(worst, abs=1e-9)


class _Recording(SQPController):
    """The controller, keeping every StepResult."""

    results: ClassVar[list] = []

    def step(self, *args, **kwargs):
        res = super().step(*args, **kwargs)
        type(self).results.append(res)
        return res


def test_run_json_violations_agree_with_a_recomputation_from_the_true_states(tmp_path):
    out = tmp_path / "run.json"
    assert main(["run", "narrow_passage", "--json", str(out)]) == 0
    metrics = json.loads(out.read_text())
    scenario = load_scenario("narrow_passage")
    log = simulate(scenario)  # noise 0: the same run
    assert metrics["steps"] == log.commands.shape[0]
    _check(metrics, log)
    assert metrics["constraints"]["obstacle"]["violation_max_mm"] is not None
    assert metrics["constraints"]["map"]["violation_max_mm"] is None  # no map here
    assert metrics["worst_violation_mm"] <= 10.0  # the defaults keep within 1 cm


def test_slack_multipliers_and_infeasible_qps_are_those_the_steps_returned():
    _Recording.results = []
    scenario = load_scenario("swap4").with_settings(["relaxation.obstacle.mode=hard"])
    log = simulate(scenario, controller_factory=_Recording)
    m = run_metrics(log, scenario.controller.mpc.input_weight)
    results = _Recording.results
    assert len(results) == log.commands.shape[0] * log.n_robots
    robot = m["constraints"]["robot"]
    slack = [r.slack["robot"] for r in results if "robot" in r.slack]
    assert robot["slack_steps"] == sum(s > 1e-4 for s in slack)
    assert robot["slack_sum_m"] == pytest.approx(sum(slack), rel=1e-12)
    ys = [r.multipliers["robot"] for r in results if "robot" in r.multipliers]
    assert robot["multiplier_max"] == pytest.approx(max(ys), rel=1e-12)
    assert robot["multiplier_p99"] == pytest.approx(np.percentile(ys, 99), rel=1e-12)
    assert robot["mode"] == "soft" and m["constraints"]["obstacle"]["mode"] == "hard"
    assert m["constraints"]["obstacle"]["slack_steps"] is None  # hard: no slack
    assert m["infeasible_qps"] == sum(r.infeasible_qps for r in results)
    assert m["fallbacks"] == sum(r.fallback is not None for r in results)
    _check(m, log)


def test_an_obstacle_softened_to_a_tiny_weight_is_violated(tmp_path):
    out = tmp_path / "run.json"
    cheap = ["--set", "relaxation.obstacle.l1_weight=1", "--set", "relaxation.obstacle.l2_weight=0"]
    unlayered = ["--set", "avoidance.safety_layer=false"]  # the QP's own rows alone
    assert main(["run", "obstacle", *cheap, *unlayered, "--json", str(out)]) == 0
    obstacle = json.loads(out.read_text())["constraints"]["obstacle"]
    assert obstacle["violation_max_mm"] > 100.0  # it flies through the keep-out zone
    assert obstacle["slack_steps"] > 0 and obstacle["slack_sum_m"] > 0
    assert obstacle["multiplier_max"] < 2.0  # a soft row's multiplier is its price
    assert main(["run", "obstacle", "--json", str(out)]) == 0
    default = json.loads(out.read_text())
    assert default["constraints"]["obstacle"]["violation_max_mm"] <= 10.0
    # with the safety layer (the default) the flown steps keep out although the plans do not
    assert main(["run", "obstacle", *cheap, "--json", str(out)]) == 0
    layered = json.loads(out.read_text())["constraints"]["obstacle"]
    assert layered["slack_steps"] > 0 and layered["violation_max_mm"] <= 1.0


def _synthetic_log(**changes) -> RunLog:
    """Two robots over two steps beside an obstacle, in a map, with a formation edge."""
    states = np.array(
        [
            [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
            [[0.5, 0.0, 0.0], [0.9, 0.0, 0.0]],  # 0.4 m apart: 2 r_safety = 0.8
            [[2.1, 0.0, 0.0], [0.9, 1.2, 0.0]],  # robot 0 is 0.1 m past the map's x = 2
        ]
    )
    table = dict(
        name="synthetic",
        dt=0.2,
        times=np.array([0.0, 0.2, 0.4]),
        states=states,
        commands=np.array([[[0.5, 0, 0], [0.9, 0, 0]], [[0.8, 0, 0], [-1.0, 0, 0]]]),
        plans=np.zeros((2, 2, 2, 3)),
        goals=np.zeros((2, 3)),
        obstacle_centres=np.tile([[0.0, 1.0]], (3, 1, 1)),  # (T+1, 1, 2)
        obstacle_radii=np.array([0.5]),
        robot_radius=0.1,
        safety_radius=0.4,
        step_time=np.zeros(4),
        solver_time=np.zeros(4),
        fallbacks=np.zeros((2, 2), bool),
        statuses=np.full((2, 2), "", dtype=object),
        reached_step=None,
        map_bounds=((-1.0, 2.0), (-1.0, 2.0)),
        formation=(FormationPhase(0.0, np.array([[0, 1]]), np.array([1.0])),),
        v_max=0.8,
        formation_band=0.05,
    )
    table.update(changes)
    return RunLog(**table)


def test_every_class_on_a_log_with_known_violations():
    m = constraint_metrics(_synthetic_log())["constraints"]
    # obstacle: reach 0.9 around (0, 1); robot 0 at (0, 0) is 1.0 away, robot 1 at
    # (0.9, 1.2) is 0.92 away: no violation; at t = 1 robot 0 at (0.5, 0): 1.118, none
    assert m["obstacle"]["violation_max_mm"] == pytest.approx(0.0)
    # robot: t = 1 0.4 apart -> 400 mm each; t = 2 1.697 apart; t = 0 1.0 apart
    assert m["robot"]["violation_max_mm"] == pytest.approx(400.0)
    assert m["map"]["violation_max_mm"] == pytest.approx(100.0)
    # band: |d - 1| - 0.05: t = 0 0, t = 1 0.55, t = 2 |1.697 - 1| - 0.05
    assert m["formation"]["violation_max_mm"] == pytest.approx(1e3 * (math.hypot(1.2, 1.2) - 1.05))
    # speed: |-1.0| - 0.8 at t = 1 robot 1; 0.9 - 0.8 at t = 0
    assert m["speed"]["violation_max_mm"] == pytest.approx(200.0)
    # a robot that left is out of the counts
    active = np.array([[True, True], [True, False], [True, False]])
    gone = constraint_metrics(_synthetic_log(active=active))["constraints"]
    assert gone["robot"]["violation_max_mm"] == pytest.approx(0.0)
    assert gone["speed"]["violation_max_mm"] == pytest.approx(100.0)
    # classes the run does not have are None, not 0
    none = constraint_metrics(
        _synthetic_log(map_bounds=None, formation_band=None, obstacle_radii=np.zeros(0))
    )["constraints"]
    assert none["map"]["violation_max_mm"] is None
    assert none["formation"]["violation_max_mm"] is None
    assert none["obstacle"]["violation_max_mm"] is None


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 9),
    st.integers(1, 7),
    st.integers(1, 40),
    st.integers(0, 2**32 - 1),
)
def test_nearest_distances_in_blocks_are_the_whole_computation(T, M, chunk, seed):
    rng = np.random.default_rng(seed)
    positions = rng.uniform(-3, 3, (T, M, 2))
    active = rng.random((T, M)) > 0.2
    d = np.linalg.norm(positions[:, :, None] - positions[:, None], axis=3)
    d[:, np.arange(M), np.arange(M)] = np.inf
    d[~active[:, :, None] | ~active[:, None, :]] = np.inf
    saved = metrics.PAIR_CHUNK
    try:
        metrics.PAIR_CHUNK = chunk  # blocks of one or a few time samples
        blocked = metrics.nearest_distances(positions, active)
        whole = metrics.nearest_distances(positions)
    finally:
        metrics.PAIR_CHUNK = saved
    assert np.array_equal(blocked, d.min(axis=2))
    d_all = np.linalg.norm(positions[:, :, None] - positions[:, None], axis=3)
    d_all[:, np.arange(M), np.arange(M)] = np.inf
    assert np.array_equal(whole, d_all.min(axis=2))

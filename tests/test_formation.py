"""Formation control: the convexified cost (eq. 4.14), scenarios and bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from linearize.formation import distance_terms, heading_terms
from sims.metrics import run_metrics
from sims.scenario import load_scenario, parse_scenario
from sims.simulator import simulate
from sqp_formation import ConfigError
from tests import processes

coord = st.floats(-5, 5, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(coord, coord, coord, coord, st.floats(0.1, 4), st.floats(0.1, 100))
def test_gauss_newton_gradient_equals_exact_gradient(px, py, qx, qy, desired, weight):
    p, q = np.array([px, py]), np.array([qx, qy])
    if np.linalg.norm(p - q) < 1e-3:
        return
    t = distance_terms(p[None], q[None], np.array([desired]), np.array([weight]))
    # gradient of w (J p + d)^2 at p: 2 w (J p + d) J
    gn = 2 * weight * t.value(p[None])[0] * t.jacobian[0]
    dist = np.linalg.norm(p - q)
    exact = 2 * weight * (dist - desired) * (p - q) / dist
    np.testing.assert_allclose(gn, exact, rtol=1e-9, atol=1e-9)
    assert np.isclose(t.value(p[None])[0], dist - desired)  # exact value at p_bar
    np.testing.assert_allclose(t.gradient()[0] + t.hessian()[0] @ p, gn, atol=1e-9)


def test_gauss_newton_value_is_first_order_nearby():
    p, q = np.array([1.0, 0.5]), np.array([-0.3, 0.2])
    t = distance_terms(p[None], q[None], np.array([1.0]), np.array([1.0]))
    dp = np.array([1e-4, -2e-4])
    lin = t.value((p + dp)[None])[0]
    exact = np.linalg.norm(p + dp - q) - 1.0
    assert abs(lin - exact) < 1e-7


def test_heading_term_penalises_the_wrapped_error():
    t = heading_terms(np.array([3.1]), np.array([-3.1]), np.array([1.0]))
    # at theta = 3.1 the wrapped error to -3.1 is -(2 pi - 6.2), not 6.2
    assert np.isclose(t.value(np.array([[3.1]]))[0], 3.1 - (2 * np.pi - 3.1))


def test_pentagon_graph_has_the_seven_delaunay_edges():
    log = simulate(load_scenario("pentagon"))
    assert log.formation[0].edges.shape == (7, 2)
    lengths = np.sort(log.formation[0].lengths)
    np.testing.assert_allclose(lengths[:5], 1.5, atol=1e-9)
    np.testing.assert_allclose(lengths[5:], 1.5 * (1 + np.sqrt(5)) / 2, atol=1e-9)


def metrics(name):
    scenario = load_scenario(name)
    return run_metrics(simulate(scenario), scenario.controller.mpc.input_weight)


def test_triangle_holds_its_shape_past_the_obstacle():
    m = metrics("triangle")
    assert m["reached"] and m["collisions"] == 0
    assert m["time_to_form_s"] is not None
    assert m["formation_rms_error_m"] <= 0.05
    assert m["min_obstacle_clearance_m"] >= 0.31


@pytest.mark.parametrize("name", ["pentagon", "reconfigure", "dropout"])
def test_formations_reach_their_shapes(name):
    m = metrics(name)
    assert m["reached"] and m["collisions"] == 0
    assert m["final_formation_max_rel_error"] <= 0.05


def test_reconfigure_reaches_with_the_safety_layer_and_the_hold_check():
    """With the hold check everywhere (radius inf) the robot left at the hexagon's centre,
    its goal 1.15 m behind it, creeps there for good (holding still keeps winning the
    merit test); within 0.5 m of the goal only, it reaches (28.4 s)."""
    scenario = load_scenario("reconfigure").with_settings(
        ["avoidance.safety_layer=true", "avoidance.safety_slide=true", "sqp.hold_check=true"]
    )
    m = run_metrics(simulate(scenario), scenario.controller.mpc.input_weight)
    assert m["reached"] and m["collisions"] == 0 and m["safety_intrusions"] == 0
    assert m["final_formation_max_rel_error"] <= 0.05


def test_dropout_closes_up_as_a_square():
    log = simulate(load_scenario("dropout"))
    assert not log.active[-1, 2] and log.active[-1].sum() == 4
    assert log.formation[-1].edges.shape == (5, 2)  # a square, triangulated
    assert 2 not in log.formation[-1].edges


BASE = {"robots": [{"start": [0.0, float(i), 0.0]} for i in range(3)]}


@pytest.mark.parametrize(
    ("formation", "pattern"),
    [
        ({"points": [[0, 0], [1, 0]], "goal": [3, 0]}, r"formation\.points: fewer template"),
        ({"shape": "triangle", "scale": 0.0, "goal": [3, 0]}, r"formation\.scale: must be pos"),
        ({"shape": "triangle", "scale": -2.0, "goal": [3, 0]}, r"formation\.scale: must be pos"),
        ({"shape": "pentagon", "scale": 1.0, "goal": [3, 0]}, r"formation\.shape"),
        ({"shape": "blob", "goal": [3, 0]}, r"formation\.shape"),
        ({"edges": [[0, 5]], "lengths": [1.0]}, r"formation\.edges\[0\]"),
        ({"edges": [[0, 1]], "lengths": [-1.0]}, r"formation\.lengths\[0\]"),
        ({"shape": "triangle", "goal": [3, 0], "colour": "red"}, r"formation\.colour: unknown"),
    ],
)
def test_bad_formations_name_the_field(formation, pattern):
    data = dict(BASE, formation=formation)
    if "edges" in formation:
        data["robots"] = [dict(r, goal=[5.0, float(i), 0.0]) for i, r in enumerate(BASE["robots"])]
    with pytest.raises(ConfigError, match=pattern):
        parse_scenario(data)


def test_bad_formation_file_is_one_line_exit_2(tmp_path):
    import sys
    from pathlib import Path

    text = "\n".join(
        [f"[[robots]]\nstart = [0.0, {i}.0, 0.0]" for i in range(3)]
        + ['[formation]\nshape = "triangle"\nscale = -1.0\ngoal = [3.0, 0.0]']
    )
    path = tmp_path / "f.toml"
    path.write_text(text)
    exe = str(Path(sys.executable).with_name("sqp-formation"))
    out = processes.run([exe, "run", str(path)], timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "formation.scale" in out.stderr


def test_converged_pair_keeps_a_hard_formation_band():
    """Two robots, 1 m apart and asked to stay within 1 +- 0.1 m (a hard band), fly side by
    side in converged mode; every plan keeps the band. (This runs the merit's band term;
    the QP's hard band rows alone keep the plans inside.)"""
    from sqp_formation import ControllerConfig, SolverConfig, SQPConfig, SQPController
    from sqp_formation.config import FormationConfig, Relaxation, RelaxationConfig
    from sqp_formation.messages import align_many
    from sqp_formation.reference import constraint_violation

    cfg = ControllerConfig(
        sqp=SQPConfig(mode="converged", max_iterations=20, tolerance=1e-5),
        solver=SolverConfig(backend="clarabel", eps_abs=1e-8, eps_rel=1e-8),
        formation=FormationConfig(band=0.1, max_neighbours=1),
        relaxation=RelaxationConfig(formation=Relaxation(mode="hard")),
    )
    goals = [(3.0, 0.6, 0.0), (3.0, -0.6, 0.0)]  # 1.2 m apart: the band wins over the goals
    robots = [SQPController(cfg, g, i) for i, g in enumerate(goals)]
    robots[0].set_formation({1: 1.0})
    robots[1].set_formation({0: 1.0})
    states = [np.array([0.0, 0.5, 0.0]), np.array([0.0, -0.5, 0.0])]
    messages = []
    for k in range(12):
        results = [r.step(q, messages=messages, k=k) for r, q in zip(robots, states, strict=True)]
        for i, res in enumerate(results):
            assert res.fallback is None and res.status.usable
            if k:
                their, valid = align_many([messages[1 - i]], k, cfg.mpc.horizon, True)
                band = constraint_violation(
                    cfg, res.plan_states, formation=(np.array([1.0]), their[:, 1:], valid[:, 1:])
                )["formation"]
                assert band < 1e-3, (k, i, band)
        messages = [res.message for res in results]
        states = [
            r.model.step(q, res.command) for r, q, res in zip(robots, states, results, strict=True)
        ]
    assert abs(np.hypot(*(states[0][:2] - states[1][:2])) - 1.0) <= 0.1 + 1e-3


@pytest.mark.parametrize("neighbour_nx", [(2,), (3, 2), (2, 2)])
def test_formation_neighbours_of_another_model_align_their_positions(neighbour_nx):
    """A polar robot (nx = 3) in formation with planar teammates (nx = 2, no heading), or
    with a mix: the step raised IndexError / ValueError; it now keeps the distance terms
    (positions) and drops the heading term, with a finite command within the bounds."""
    from sqp_formation import ControllerConfig, SQPController
    from sqp_formation.config import FormationConfig
    from sqp_formation.messages import PlanMessage

    cfg = ControllerConfig(formation=FormationConfig(max_neighbours=2))
    ctl = SQPController(cfg, (3.0, 0.0, 0.0), robot_id=0)
    N = cfg.mpc.horizon
    ctl.set_formation({j + 1: 1.0 for j in range(len(neighbour_nx))})
    msgs = [
        PlanMessage(j + 1, 0, 0.0, np.arange(N + 1), np.tile([0.5 * j, 1.0, 0.0][:nx], (N + 1, 1)))
        for j, nx in enumerate(neighbour_nx)
    ]
    result = ctl.step(np.zeros(3), (), msgs, k=1)
    assert np.all(np.isfinite(result.command))
    assert np.all(result.command >= ctl.u_min) and np.all(result.command <= ctl.u_max)
    alone = SQPController(cfg, (3.0, 0.0, 0.0), robot_id=0).step(np.zeros(3), (), msgs, k=1)
    assert not np.allclose(result.command, alone.command, atol=1e-3)  # the formation acts

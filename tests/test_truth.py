"""``truth`` computes, bit for bit, what the controller's own merit and violations compute.

Closed-loop steps of real scenarios (converged mode, so that the merit is evaluated at every
iterate; with map bounds, a formation band and hard classes in some) record every argument
the controller hands to ``_merit`` and ``_violations``; ``truth.merit`` and
``truth.violations`` on the same arguments must return the same floats (``==``).
"""

from dataclasses import replace

import numpy as np
import pytest

from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation import truth
from sqp_formation.config import Relaxation, SQPConfig
from sqp_formation.controller import SQPController

STEPS = 12


def _scenario(name: str, variant: str):
    scenario = load_scenario(name)
    c = scenario.controller
    c = replace(c, sqp=SQPConfig(mode="converged", max_iterations=6, trust_region=0.5))
    if variant == "map":
        points = np.array([[*r.start[:2], *r.goal[:2]] for r in scenario.robots]).reshape(-1, 2)
        (x0, y0), (x1, y1) = points.min(axis=0), points.max(axis=0)
        c = replace(c, mpc=replace(c.mpc, map_bounds=((x0 - 0.3, x1 + 0.3), (y0 - 0.3, y1 + 0.3))))
    if variant == "band":
        c = replace(c, formation=replace(c.formation, band=0.05))
    if variant == "hard":
        hard = Relaxation("hard")
        c = replace(c, relaxation=replace(c.relaxation, map=hard, formation=hard))
        c = replace(c, formation=replace(c.formation, band=0.2))
    return replace(scenario, controller=c, duration=STEPS * c.mpc.dt)


def _checked_runs(scenario) -> tuple[int, int]:
    """Run ``scenario``; compare every merit and violation the controllers compute."""
    counts = {"merit": 0, "violations": 0}

    def factory(config, goal, robot_id):
        ctl = SQPController(config, goal, robot_id)
        own_merit, own_violations = ctl._merit, ctl._violations

        def checked_merit(X, W, centres, radii, sub, formation):
            value = own_merit(X, W, centres, radii, sub, formation)
            inputs = ctl._model_inputs(X, W)
            ours = truth.merit(
                ctl.config,
                ctl.goal,
                X,
                inputs,
                ctl._last_command,
                centres,
                radii,
                sub.halfplanes.get("robot"),
                formation,
            )
            assert ours == value
            counts["merit"] += 1
            return value

        def checked_violations(states, predicted, radii):
            out = own_violations(states, predicted, radii)
            expected = dict(out, robot=ctl._robot_violation(states))
            ours = truth.violations(ctl.config, states, predicted, radii, ctl._last_robot_terms)
            assert ours == expected
            assert list(ours) == list(expected)
            counts["violations"] += 1
            return out

        ctl._merit, ctl._violations = checked_merit, checked_violations
        return ctl

    simulate(scenario, controller_factory=factory, stop_when_reached=False)
    return counts["merit"], counts["violations"]


CASES = [
    ("obstacle", "map"),
    ("swap4", "plain"),
    ("swap4", "map"),
    ("pentagon", "band"),
    ("pentagon", "hard"),
]


@pytest.mark.parametrize(("name", "variant"), CASES)
def test_merit_and_violations_are_the_controllers(name, variant):
    merits, violations = _checked_runs(_scenario(name, variant))
    assert merits > STEPS and violations >= STEPS


def test_violations_are_zero_for_a_plan_that_keeps_out():
    scenario = load_scenario("obstacle")
    cfg = scenario.controller
    N = cfg.mpc.horizon
    states = np.zeros((N + 1, 3))
    centres = np.full((1, N, 2), 5.0)
    out = truth.violations(cfg, states, centres, np.array([0.5]), None)
    assert out == {"obstacle": 0.0, "map": 0.0, "robot": 0.0}
    inside = truth.violations(cfg, states, np.zeros((1, N, 2)), np.array([0.5]), None)
    assert inside["obstacle"] == pytest.approx(0.5 + cfg.robot.safety_radius)

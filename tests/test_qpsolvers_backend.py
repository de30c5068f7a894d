"""QP back-ends through qpsolvers: the same answers as native OSQP."""

import sys
from pathlib import Path

import numpy as np
import pytest

from sims.metrics import run_metrics
from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation import ConfigError
from sqp_formation.qpsolvers_backend import check_solver_name, installed_solvers
from tests import processes


def tight(scenario, backend):
    return scenario.with_solver(backend, eps_abs=1e-6, eps_rel=1e-6, max_iter=20000)


def test_clarabel_matches_osqp_on_one_robot():
    a = simulate(tight(load_scenario("obstacle"), "osqp"))
    b = simulate(tight(load_scenario("obstacle"), "clarabel"))
    T = min(len(a.states), len(b.states))
    assert np.abs(a.states[:T] - b.states[:T]).max() < 0.02


def test_clarabel_gives_the_same_closed_loop_result_on_swap4():
    results = {}
    for backend in ("osqp", "clarabel"):
        scenario = tight(load_scenario("swap4"), backend)
        results[backend] = run_metrics(simulate(scenario), scenario.controller.mpc.input_weight)
    o, c = results["osqp"], results["clarabel"]
    assert o["reached"] and c["reached"]
    assert o["collisions"] == c["collisions"] == 0
    assert abs(o["mean_path_length_m"] - c["mean_path_length_m"]) <= 0.03 * o["mean_path_length_m"]
    assert abs(o["travel_time_s"] - c["travel_time_s"]) <= 1.0


def test_unknown_solver_is_an_error_listing_the_installed_ones():
    assert "clarabel" in installed_solvers() and "osqp" in installed_solvers()
    with pytest.raises(ConfigError, match=r"^solver: .*'nope'.*installed: .*clarabel"):
        check_solver_name("nope")
    exe = str(Path(sys.executable).with_name("sqp-formation"))
    out = processes.run([exe, "run", "obstacle", "--solver", "nope"], timeout=60)
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1 and "installed:" in out.stderr


def test_without_the_solvers_extra_only_osqp_is_installed(monkeypatch, capsys):
    """The core install (numpy, scipy, osqp): ``--solver`` still works for osqp and names
    the field for the others, without a traceback."""
    from sims.cli import main
    from sqp_formation import ControllerConfig, SolverConfig, SQPController

    monkeypatch.setitem(sys.modules, "qpsolvers", None)  # import raises ImportError
    monkeypatch.setitem(sys.modules, "piqp", None)
    assert installed_solvers() == ["osqp"]
    with pytest.raises(ConfigError, match=r"^solver: unknown or not installed: 'clarabel'"):
        check_solver_name("clarabel")
    for name in ("piqp", "osqp+piqp"):
        config = ControllerConfig(solver=SolverConfig(backend=name))
        with pytest.raises(ConfigError, match=r"^solver\.backend: .*needs PIQP"):
            SQPController(config, goal=(1.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match=r"^solver: .*'clarabel'"):
        SQPController(ControllerConfig(solver=SolverConfig(backend="clarabel")), (1.0, 0.0, 0.0))
    assert main(["run", "single", "--solver", "osqp+piqp"]) == 2
    assert "osqp+piqp" in capsys.readouterr().err
    assert main(["run", "single", "--solver", "osqp"]) == 0


@pytest.fixture(scope="module")
def obstacle_qp():
    """The obstacle robot's QP at its fifth step, as the closed loop gave it to OSQP."""
    from tests.closed_loop_qps import capture, load

    qp, log, _ = capture("obstacle")
    load(qp, log[4].values)
    return qp


@pytest.mark.filterwarnings("ignore:.*(SCS returned|Clarabel.rs terminated)")
@pytest.mark.parametrize("solver", ["scs", "highs", "clarabel"])
def test_the_solvers_with_limits_get_max_iter_as_their_iteration_limit(obstacle_qp, solver):
    """Without it SCS ran a QP for 20 s and HiGHS's QP solver never returned (no limit)."""
    from dataclasses import replace

    from sqp_formation.qpsolvers_backend import QpsolversBackend
    from sqp_formation.status import SolveStatus

    settings = obstacle_qp.config.solver
    n = obstacle_qp.n
    free = QpsolversBackend(obstacle_qp, settings, solver).solve(np.zeros(n), None, True)
    one = QpsolversBackend(obstacle_qp, replace(settings, max_iter=1), solver)
    assert free.status is SolveStatus.SOLVED
    assert one.solve(np.zeros(n), None, True).status is not SolveStatus.SOLVED


@pytest.mark.filterwarnings("ignore:.*(SCS returned|Clarabel.rs terminated)")
@pytest.mark.parametrize("solver", ["scs", "highs", "clarabel"])
def test_the_solvers_with_limits_stop_at_the_time_limit(obstacle_qp, solver):
    from dataclasses import replace

    from sqp_formation.qpsolvers_backend import QpsolversBackend
    from sqp_formation.status import SolveStatus

    settings = replace(obstacle_qp.config.solver, time_limit=1e-9)  # shorter than any solve
    result = QpsolversBackend(obstacle_qp, settings, solver).solve(
        np.zeros(obstacle_qp.n), None, True
    )
    assert result.status is not SolveStatus.SOLVED


def test_a_ctrl_c_during_clarabels_set_up_is_a_keyboard_interrupt(monkeypatch):
    """qpsolvers' Clarabel wrapper turns whatever its set-up raises, Ctrl-C included, into
    a ProblemError; the back-end raises the KeyboardInterrupt again instead of calling it a
    failed solve (before, `compare` went on after about one press in four)."""
    import clarabel

    from sqp_formation import SQPController

    scenario = load_scenario("swap4").with_solver("clarabel")
    robot = scenario.robots[0]
    ctl = SQPController(scenario.controller, np.array(robot.goal), 0)
    assert ctl.step(np.array(robot.start), [], [], k=0).fallback is None

    def pressed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(clarabel, "DefaultSolver", pressed)
    with pytest.raises(KeyboardInterrupt):
        ctl.step(np.array(robot.start), [], [], k=1)
    monkeypatch.setattr(clarabel, "DefaultSolver", lambda *a, **k: 1 / 0)  # any other error
    assert ctl.step(np.array(robot.start), [], [], k=2).fallback is not None


@pytest.mark.parametrize("solver", ["scs", "highs", "clarabel"])
def test_a_bounded_solver_solves_with_ctrl_c_held_in_its_thread(obstacle_qp, solver, monkeypatch):
    """SCS's own SIGINT handler took a press in a solve and returned "interrupted", which
    qpsolvers gives as no solution: a failed step, the press lost (7 of 40 reached Python in
    a loop of steps). With SIGINT held for the solve, the press waits for its end (40 of
    40); the solvers without our limits stay interruptible."""
    import signal

    import qpsolvers

    from sqp_formation.qpsolvers_backend import QpsolversBackend

    masks = []
    solve = qpsolvers.solve_problem

    def spy(*args, **kwargs):
        masks.append(signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, ()))
        return solve(*args, **kwargs)

    monkeypatch.setattr(qpsolvers, "solve_problem", spy)
    backend = QpsolversBackend(obstacle_qp, obstacle_qp.config.solver, solver)
    backend.solve(np.zeros(obstacle_qp.n), None, True)
    assert masks == [True]
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, ())  # released


def test_an_scs_solve_its_handler_interrupted_raises_the_ctrl_c_again(obstacle_qp, monkeypatch):
    """SCS's status -5 is its SIGINT handler's: the press is the program's, raised again."""
    import qpsolvers

    from sqp_formation.qpsolvers_backend import QpsolversBackend

    def interrupted(problem, solver, **options):
        solution = qpsolvers.Solution(problem)
        solution.found, solution.x = False, np.zeros(obstacle_qp.n)
        solution.extras = {"status_val": -5}
        return solution

    monkeypatch.setattr(qpsolvers, "solve_problem", interrupted)
    backend = QpsolversBackend(obstacle_qp, obstacle_qp.config.solver, "scs")
    with pytest.raises(KeyboardInterrupt):
        backend.solve(np.zeros(obstacle_qp.n), None, True)


def test_importing_qpsolvers_leaves_no_thread_that_takes_a_ctrl_c():
    """qpsolvers imports every solver it finds, and one of them starts a thread: started
    with SIGINT open, it took presses meant for the solving thread. Run in a fresh process
    that blocks SIGINT while it imports numpy, as the console script does."""
    code = (
        "import os, signal\n"
        "signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})\n"
        "import numpy\n"
        "from sqp_formation.qpsolvers_backend import installed_solvers\n"
        "signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})\n"
        "installed_solvers()\n"
        "main = os.getpid()\n"
        "for t in os.listdir('/proc/self/task'):\n"
        "    if int(t) == main:\n"
        "        continue\n"
        "    status = open(f'/proc/self/task/{t}/status').read()\n"
        "    mask = [x for x in status.splitlines() if x.startswith('SigBlk')][0]\n"
        "    print(t, int(mask.split()[1], 16) & 2 == 2)\n"
    )
    out = processes.run([sys.executable, "-c", code], timeout=60)
    assert out.returncode == 0, out.stderr
    rows = out.stdout.split()  # none: no thread at all, nothing to take a press
    assert all(blocked == "True" for blocked in rows[1::2]), out.stdout

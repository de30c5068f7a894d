"""The exact-penalty threshold, measured on QPs captured from real closed-loop runs.

A class of rows made hard, the run records each step's largest multiplier |y| of the
class's rows (``StepResult.multipliers``). Softening those rows with an L1 slack of
weight w (l <= a z + s, s >= 0, cost w s; two-sided rows get one slack per side) gives
the hard solution exactly when w exceeds the rows' largest multiplier, and another
solution (slack spent) when w is below it (for multipliers that are not unique: below the
smallest over the optimal multipliers). Both directions are checked on the captured
QPs, solved to high accuracy by Clarabel.

"The hard solution" is compared on the plan's positions (x, y of q_1..q_N, m) to 1e-6
and on every decision variable to 1e-4: the heading and yaw rate do not enter the
constraints and weigh 0.1 and 0.05 in the cost, so an interior-point solution is only
accurate to about 1e-5 there (measured: positions within 1e-6, headings within 4e-6,
yaw rates within 2e-5 on these QPs).
"""

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp

from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation.config import Relaxation
from sqp_formation.controller import SQPController
from sqp_formation.status import SolveStatus

clarabel = pytest.importorskip("clarabel")

INF = 1e19  # OSQP's bounds at or beyond 1e30 are infinite; ours are 1e20 or inf
#: OSQP settings of the hard runs: polished, so the recorded multipliers are accurate
TIGHT = ["solver.eps_abs=1e-7", "solver.eps_rel=1e-7", "solver.polish=true"]
CASES = [("swap4", "robot"), ("obstacle", "obstacle")]
PER_RUN = 6  # captured QPs checked per run (spread over the run's active ones)


def _hard(name: str, cls: str):
    scenario = load_scenario(name).with_settings([*TIGHT, "solver.max_iter=100000"])
    c = scenario.controller
    relaxation = replace(c.relaxation, **{cls: Relaxation(mode="hard")})
    return replace(scenario, controller=replace(c, relaxation=relaxation))


def _capture(name: str, cls: str) -> tuple[list[dict], float]:
    """Closed-loop run with ``cls`` hard; the QPs of the steps whose first (and only) QP
    was solved and used, with the multiplier the step recorded; and the run's largest."""
    captured, recorded = [], []

    class Capturing(SQPController):
        def step(self, *args, **kwargs):
            res = super().step(*args, **kwargs)
            if cls in res.multipliers:
                recorded.append(res.multipliers[cls])
            used = res.fallback is None and res.sqp_iterations == 1 and not res.recovered
            if used and res.infeasible_qps == 0 and res.status is SolveStatus.SOLVED:
                qp = self.qp
                captured.append(
                    {
                        "P": qp.P.copy(),
                        "q": qp.q.copy(),
                        "A": qp.A.copy(),
                        "l": qp.l.copy(),
                        "u": qp.u.copy(),
                        "rows": qp.class_rows[cls][0].copy(),
                        "recorded": res.multipliers[cls],
                        "positions": _position_index(qp.state_slice, self.nx),
                    }
                )
            return res

    log = simulate(_hard(name, cls), controller_factory=Capturing)
    assert log.reached_step is not None, f"{name} with hard {cls} rows did not reach"
    return captured, max(recorded)


def _position_index(states: slice, nx: int) -> np.ndarray:
    """Indices in z of x, y of every predicted state."""
    index = np.arange(states.start, states.stop).reshape(-1, nx)
    return index[:, :2].ravel()


def _same(qp, z) -> bool:
    """The plan ``z`` (the QP's variables) is the hard solution (see the module notes)."""
    zh = qp["z"]
    return bool(np.abs(z - zh)[qp["positions"]].max() <= 1e-6 and np.abs(z - zh).max() <= 1e-4)


def _differs(qp, z) -> bool:
    """The plan's positions are not those of the hard solution (by more than 1e-5 m)."""
    return bool(np.abs(z - qp["z"])[qp["positions"]].max() > 1e-5)


def _solve(P, q, A, lower, upper) -> tuple[np.ndarray, np.ndarray]:
    """min 1/2 z'Pz + q'z s.t. lower <= Az <= upper (P upper triangular) by Clarabel,
    tight: (z, y) with y the rows' multipliers (y > 0 where the upper bound binds)."""
    A = sp.csr_matrix(A)
    eq = (np.abs(lower) < INF) & (np.abs(upper) < INF) & (lower == upper)
    up = (np.abs(upper) < INF) & ~eq
    lo = (np.abs(lower) < INF) & ~eq
    M = sp.vstack([A[eq], A[up], -A[lo]]).tocsc()
    b = np.concatenate([lower[eq], upper[up], -lower[lo]])
    cones = [
        clarabel.ZeroConeT(int(eq.sum())),
        clarabel.NonnegativeConeT(int(up.sum() + lo.sum())),
    ]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-11
    settings.tol_ktratio = 1e-9
    # accuracy over speed: no equilibration, deep iterative refinement (a hard row with
    # |y| ~ 1e4 otherwise leaves errors of 1e-6 in the inputs)
    settings.equilibrate_enable = False
    settings.static_regularization_constant = 1e-12
    settings.iterative_refinement_reltol = settings.iterative_refinement_abstol = 1e-15
    settings.iterative_refinement_max_iter = 50
    settings.max_iter = 400
    sol = clarabel.DefaultSolver(sp.triu(P).tocsc(), q, M, b, cones, settings).solve()
    assert str(sol.status) == "Solved", sol.status
    dual = np.array(sol.z)
    ne, nu = int(eq.sum()), int(up.sum())
    y = np.zeros(A.shape[0])
    y[eq] = dual[:ne]
    y[up] += dual[ne : ne + nu]
    y[lo] -= dual[ne + nu :]
    return np.array(sol.x), y


def _soften(qp: dict, weight: float):
    """The QP with an L1 slack (cost ``weight`` per unit) on every finite side of the
    class's rows: l <= a z + s and a z - t <= u, s, t >= 0."""
    P, q, A, lo, up, rows = qp["P"], qp["q"], qp["A"], qp["l"], qp["u"], qp["rows"]
    m, n = A.shape
    lower = [int(r) for r in rows if abs(lo[r]) < INF]
    upper = [int(r) for r in rows if abs(up[r]) < INF]
    k = len(lower) + len(upper)
    S = sp.csc_matrix(
        ([1.0] * len(lower) + [-1.0] * len(upper), (lower + upper, range(k))), shape=(m, k)
    )
    A2 = sp.vstack([sp.hstack([A, S]), sp.hstack([sp.csc_matrix((k, n)), sp.eye(k)])])
    P2 = sp.block_diag([P, sp.csc_matrix((k, k))]).tocsc()
    q2 = np.concatenate([q, np.full(k, weight)])
    l2 = np.concatenate([lo, np.zeros(k)])
    u2 = np.concatenate([up, np.full(k, np.inf)])
    return P2, q2, A2.tocsc(), l2, u2


@pytest.fixture(scope="module", params=CASES, ids=[f"{s}-{c}" for s, c in CASES])
def run(request):
    """(active QPs with their exact hard solution, the run's recorded max multiplier)."""
    name, cls = request.param
    captured, run_max = _capture(name, cls)
    active = []
    for qp in captured:
        z, y = _solve(qp["P"], qp["q"], qp["A"], qp["l"], qp["u"])
        qp["z"], qp["y_max"] = z, float(np.abs(y[qp["rows"]]).max())
        if qp["y_max"] > 1.0:  # the class binds: a threshold to find
            active.append(qp)
    assert len(active) >= 3, f"{name}: only {len(active)} QPs with binding {cls} rows"
    pick = np.linspace(0, len(active) - 1, min(PER_RUN, len(active))).round().astype(int)
    return [active[i] for i in sorted(set(pick))], run_max


def _soft_solution(qp, weight):
    z, _ = _solve(*_soften(qp, weight))
    n = qp["z"].size
    return z[:n], z[n:]


def test_above_the_runs_recorded_max_multiplier_soft_is_the_hard_solution(run):
    qps, run_max = run
    for qp in qps:
        assert qp["recorded"] <= run_max
        z, slack = _soft_solution(qp, 1.1 * run_max)
        assert _same(qp, z)
        assert slack.max() <= 1e-6


def test_above_a_steps_recorded_multiplier_soft_is_hard_and_below_it_is_not(run):
    qps, _ = run
    for qp in qps:
        z, slack = _soft_solution(qp, 1.25 * qp["recorded"])
        assert _same(qp, z)
        assert slack.max() <= 1e-6
        z, slack = _soft_solution(qp, 0.5 * qp["recorded"])
        assert _differs(qp, z)  # a different solution ...
        assert slack.max() > 1e-6  # ... that spends slack


def test_the_threshold_is_the_smallest_multiplier_not_the_interior_points(run):
    """Where the hard QP's multipliers are not unique (rows of one stage binding
    together), the exact threshold is the smallest ||y|| of the optimal multipliers:
    the polished (vertex) multiplier OSQP records is never above the interior-point
    solver's central one by more than the tolerance, and both are thresholds."""
    qps, _ = run
    for qp in qps:
        assert qp["recorded"] <= qp["y_max"] * (1 + 1e-3)
        z, _ = _soft_solution(qp, 1.25 * qp["y_max"])
        assert _same(qp, z)

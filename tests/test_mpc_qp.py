"""The assembled QP against an independent cvxpy model of the same convex subproblem."""

import cvxpy as cp
import numpy as np
import pytest

from sqp_formation import (
    ControllerConfig,
    MPCConfig,
    Obstacle,
    Relaxation,
    RelaxationConfig,
    SolverConfig,
    SQPConfig,
    SQPController,
)
from sqp_formation.mpc_qp import MPCQuadraticProgram

TIGHT = SolverConfig(eps_abs=1e-11, eps_rel=1e-11, polish=True, max_iter=400_000)
OBSTACLES = [Obstacle((2.0, 0.05), 0.5), Obstacle((3.0, 1.5), 0.3, velocity=(0.0, -0.2))]


def config(mode: str, model: str = "polar") -> ControllerConfig:
    rel = Relaxation(mode)
    return ControllerConfig(
        mpc=MPCConfig(model=model, map_bounds=((-1.0, 6.0), (-0.9, 3.0))),
        relaxation=RelaxationConfig(obstacle=rel, map=rel),
        solver=TIGHT,
        sqp=SQPConfig(rest_damping=50.0),  # the rest damping's rows in the model too
        max_obstacles=3,
    )


def drive(cfg: ControllerConfig, steps: int):
    """A controller part-way along the obstacle scenario, and the state it is at."""
    goal = [4.0, 0.0, 0.0] if cfg.mpc.model == "polar" else [4.0, 0.0]
    ctl = SQPController(cfg, goal)
    q = np.zeros(ctl.nx)
    for k in range(steps):
        obs = [ob.at(0.2 * k) for ob in OBSTACLES]
        q = ctl.model.step(q, ctl.step(q, obs).command)
    return ctl, q, [ob.at(0.2 * steps) for ob in OBSTACLES]


def cvxpy_minimiser(cfg: ControllerConfig, sub, nx: int, nu: int):
    mpc, N = cfg.mpc, cfg.mpc.horizon
    if nx == 3:
        # inputs [a, b, omega] (world velocity): v^2 = a^2 + b^2 exact, Delta omega exact;
        # phi, Delta v and Delta phi enter as the subproblem's Gauss–Newton residuals
        W, Wf = np.array(mpc.state_weight), np.array(mpc.terminal_weight)
        R = np.array([mpc.input_weight[0], mpc.input_weight[0], mpc.input_weight[2]])
        E = np.array([0.0, 0.0, mpc.effort_weight[2]])
    else:
        W, Wf = np.array(mpc.state_weight[:2]), np.array(mpc.terminal_weight[:2])
        R, E = np.full(2, mpc.input_weight[0]), np.full(2, mpc.effort_weight[0])
    X = cp.Variable((N + 1, nx))
    U = cp.Variable((N, nu))
    target = np.tile(sub.goal, (N + 1, 1))
    if sub.heading_targets is not None:
        target[:, 2] = sub.heading_targets
    weights = np.vstack([np.tile(W, (N, 1)), Wf])
    cost = cp.sum(cp.multiply(weights, cp.square(X - target)))  # eq. 4.6, state part
    cost += cp.sum(cp.multiply(np.tile(R, (N, 1)), cp.square(U)))  # eq. 4.6, input part
    dU = cp.vstack([cp.reshape(U[0] - sub.effort_reference, (1, nu), order="C"), U[1:] - U[:-1]])
    cost += cp.sum(cp.multiply(np.tile(E, (N, 1)), cp.square(dU)))  # eq. 4.9 with du_0
    if nx == 3:
        a, b, th = U[:, 0], U[:, 1], X[:-1, 2]
        a_prev = cp.hstack([0.0, a[:-1]])  # row 0's "previous" Jacobian is zero anyway
        b_prev = cp.hstack([0.0, b[:-1]])
        th_prev = cp.hstack([0.0, th[:-1]])
        columns = {
            "phi": [a, b, th],
            "dv": [a, b, a_prev, b_prev],
            "dphi": [a, b, th, a_prev, b_prev, th_prev],
        }
        for name, cols in columns.items():
            t = sub.gauss_newton[name]
            J = t.jacobian.copy()
            if name != "phi":
                J[0, len(cols) // 2 :] = 0.0
            r = t.constant + sum(cp.multiply(J[:, i], c) for i, c in enumerate(cols))
            cost += cp.sum(cp.multiply(t.weight, cp.square(r)))
        if "rest_prox" in sub.gauss_newton:  # slow stages' (a, b) near the shifted plan's
            t = sub.gauss_newton["rest_prox"]
            r = t.constant + cp.multiply(
                t.jacobian[:, 0], cp.reshape(U[:, :2], (2 * N,), order="C")
            )
            cost += cp.sum(cp.multiply(t.weight, cp.square(r)))
    d = sub.dynamics
    cons = [X[0] == sub.state0, U >= sub.input_lower, U <= sub.input_upper]
    if nx == 3:
        for j in range(4):
            proj = cp.multiply(sub.speed_normals[:, j, 0], U[:, 0]) + cp.multiply(
                sub.speed_normals[:, j, 1], U[:, 1]
            )
            lower, upper = np.full(N, -sub.speed_bound), np.full(N, sub.speed_bound)
            if j == 0 and sub.speed_forward is not None:
                lower = sub.speed_forward.copy()
            if sub.speed_cone is not None:  # one-sided facets 0 and 3 at the cone's stages
                if j == 0:
                    lower[sub.speed_cone] = 0.0
                if j == 3:
                    upper[sub.speed_cone] = 0.0
            cons += [proj <= upper, proj >= lower]
    cons += [X[n + 1] == d.A[n] @ X[n] + d.B[n] @ U[n] + d.c[n] for n in range(N)]
    (xmin, xmax), (ymin, ymax) = mpc.map_bounds
    lo, hi = np.array([xmin, ymin]), np.array([xmax, ymax])
    pos = X[1:, :2]
    rel_map, rel_obs = cfg.relaxation.map, cfg.relaxation.obstacle
    if rel_map.soft:
        s = cp.Variable((N, 2), nonneg=True)
        cons += [pos + s >= np.tile(lo, (N, 1)), pos - s <= np.tile(hi, (N, 1))]
        cost += rel_map.l1_weight * cp.sum(s) + rel_map.l2_weight * cp.sum_squares(s)
    else:
        cons += [pos >= np.tile(lo, (N, 1)), pos <= np.tile(hi, (N, 1))]
    hp = sub.halfplanes["obstacle"]
    for slot in range(hp.active.shape[0]):
        rows = np.flatnonzero(hp.active[slot])
        if rows.size == 0:
            continue
        lhs = cp.multiply(hp.normal[slot, rows, 0], pos[rows, 0]) + cp.multiply(
            hp.normal[slot, rows, 1], pos[rows, 1]
        )
        if rel_obs.soft:
            s = cp.Variable(rows.size, nonneg=True)
            cons.append(lhs + s >= hp.offset[slot, rows])
            cost += rel_obs.l1_weight * cp.sum(s) + rel_obs.l2_weight * cp.sum_squares(s)
        else:
            cons.append(lhs >= hp.offset[slot, rows])
    problem = cp.Problem(cp.Minimize(cost), cons)
    problem.solve(
        solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, max_iter=500
    )
    assert problem.status == cp.OPTIMAL
    return X.value, U.value


@pytest.mark.parametrize("mode", ["hard", "soft"])
@pytest.mark.parametrize("model", ["polar", "single_integrator"])
@pytest.mark.parametrize("steps", [0, 8, 14])
def test_qp_minimiser_equals_independent_cvxpy_model(mode, model, steps):
    cfg = config(mode, model)
    ctl, q, obs = drive(cfg, steps)
    sub = ctl.subproblem(q, obs)
    ctl.qp.write(sub)
    result = ctl.backend.solve(np.zeros(ctl.qp.n), None, hessian_changed=True)
    assert result.status.usable, result.status
    X_ref, U_ref = cvxpy_minimiser(cfg, sub, ctl.nx, ctl.nu)
    np.testing.assert_allclose(result.x[ctl.qp.states], X_ref, atol=1e-4)
    np.testing.assert_allclose(result.x[ctl.qp.inputs], U_ref, atol=1e-4)


def test_some_obstacle_constraint_is_active_in_the_compared_problem():
    """Guard for the test above: the compared problems are not unconstrained."""
    cfg = config("hard")
    ctl, q, obs = drive(cfg, 8)
    sub = ctl.subproblem(q, obs)
    ctl.qp.write(sub)
    x = ctl.backend.solve(np.zeros(ctl.qp.n), None, hessian_changed=True).x
    rows = ctl.qp.blocks["obstacle"].rows
    slack = (ctl.qp.A @ x)[rows] - ctl.qp.l[rows]
    assert np.min(slack) < 1e-6


@pytest.mark.parametrize("mode", ["hard", "soft"])
def test_in_place_update_equals_rebuild_from_scratch(mode):
    cfg = config(mode)
    ctl, q, obs = drive(cfg, 10)
    sub = ctl.subproblem(q, obs)
    ctl.qp.write(sub)
    fresh = MPCQuadraticProgram(cfg, ctl.nx, ctl.nu, ctl.qp.structure)
    fresh.write(sub)
    for name in ("q", "l", "u"):
        np.testing.assert_array_equal(getattr(ctl.qp, name), getattr(fresh, name))
    for name in ("A", "P"):
        a, b = getattr(ctl.qp, name), getattr(fresh, name)
        np.testing.assert_array_equal(a.indptr, b.indptr)
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.data, b.data)


def test_pattern_is_fixed_at_setup():
    cfg = config("soft")
    ctl = SQPController(cfg, [4.0, 0.0, 0.0])
    nnz = (ctl.qp.A.nnz, ctl.qp.P.nnz)
    indices = ctl.qp.A.indices.copy()
    q = np.zeros(3)  # at rest: many Jacobian entries are exactly zero
    for k in range(5):
        q = ctl.model.step(q, ctl.step(q, OBSTACLES[:1] if k % 2 else OBSTACLES).command)
        assert (ctl.qp.A.nnz, ctl.qp.P.nnz) == nnz
        np.testing.assert_array_equal(ctl.qp.A.indices, indices)


def test_data_size_is_the_largest_finite_bound():
    cfg = config("soft")
    ctl, q, obs = drive(cfg, 3)
    qp = ctl.qp
    qp.write(ctl.subproblem(q, obs))
    bounds = np.concatenate([qp.l, qp.u])
    finite = bounds[np.abs(bounds) < 1e30]
    assert np.any(np.abs(bounds) >= 1e30)  # infinite bounds exist and are left out
    assert qp.data_size() == np.max(np.abs(finite))
    qp.l[qp.init_rows[0]] = -37.5  # the measured x far out
    assert qp.data_size() == 37.5

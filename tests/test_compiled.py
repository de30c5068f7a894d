"""``sqp_formation._compiled``: each private-API shortcut against its public fallback.

Both paths run here: the private kernels and the compiled OSQP solver as found in the
installed scipy and osqp, and the public fallbacks they give way to when missing.
"""

import builtins
import importlib
from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp

from sims.scenario import load_scenario
from sims.simulator import simulate
from sqp_formation import _compiled
from sqp_formation.controller import SQPController


def _matrix(rng, m, n, fmt):
    A = sp.random(m, n, density=0.1, random_state=np.random.RandomState(rng.integers(1 << 31)))
    return A.tocsc() if fmt == "csc" else A.tocsr()


@pytest.mark.parametrize("fmt", ["csc", "csr"])
@pytest.mark.parametrize("seed", range(3))
def test_private_and_public_products_agree(fmt, seed):
    rng = np.random.default_rng(seed)
    m, n = 37, 23
    A = _matrix(rng, m, n, fmt)
    z = rng.normal(size=n)
    private = _compiled.csc_matvec if fmt == "csc" else _compiled.csr_matvec
    public = _compiled.public_csc_matvec if fmt == "csc" else _compiled.public_csr_matvec
    results = []
    for f in (private, public):
        out = np.zeros(m)
        f(m, n, A.indptr, A.indices, A.data, z, out)
        results.append(out)
    np.testing.assert_array_equal(results[0], A @ z)  # into zeros: the same kernel
    np.testing.assert_array_equal(results[1], A @ z)
    start = rng.normal(size=m)  # into a nonzero out: the sum, up to rounding
    for f in (private, public):
        out = start.copy()
        f(m, n, A.indptr, A.indices, A.data, z, out)
        np.testing.assert_allclose(out, start + A @ z, rtol=1e-13, atol=1e-13)


def test_installed_scipy_has_the_private_kernels():
    # the speed the QP was measured at; if this fails, the public products are in use
    assert _compiled.HAVE_SPARSETOOLS
    assert _compiled.csc_matvec is not _compiled.public_csc_matvec


def test_a_missing_private_module_selects_the_public_products(monkeypatch):
    real_import = builtins.__import__

    def no_sparsetools(name, *args, **kwargs):
        if name == "scipy.sparse._sparsetools":
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_sparsetools)
    try:
        module = importlib.reload(_compiled)
        assert not module.HAVE_SPARSETOOLS
        assert module.csc_matvec is module.public_csc_matvec
        assert module.csr_matvec is module.public_csr_matvec
    finally:
        monkeypatch.undo()
        importlib.reload(_compiled)
    assert _compiled.HAVE_SPARSETOOLS


class _NoExtension:
    """An ``osqp.OSQP`` stand-in's compiled part that lacks a call the back-end makes."""

    def solve(self):  # pragma: no cover - never called
        raise AssertionError


def test_osqp_extension_is_found_and_refused_when_incomplete():
    import osqp

    solver = osqp.OSQP()
    eye = sp.csc_matrix(np.eye(2))
    solver.setup(P=eye, q=np.zeros(2), A=eye, l=-np.ones(2), u=np.ones(2), verbose=False)
    assert _compiled.osqp_extension(solver) is solver._solver
    solver._solver = _NoExtension()
    assert _compiled.osqp_extension(solver) is None
    assert _compiled.osqp_extension(object()) is None


def _run(scenario, public: bool, monkeypatch) -> list:
    """Every StepResult of ``scenario``, OSQP reached through its compiled solver or
    (``public``) through the public ``OSQP`` methods only."""
    if public:
        monkeypatch.setattr(_compiled, "osqp_extension", lambda solver: None)
    results = []

    def factory(config, goal, robot_id):
        ctl = SQPController(config, goal, robot_id)
        assert (ctl.backend._ext is None) == public
        step = ctl.step

        def recorded(*args, **kwargs):
            results.append(step(*args, **kwargs))
            return results[-1]

        ctl.step = recorded
        return ctl

    simulate(scenario, controller_factory=factory, stop_when_reached=False)
    monkeypatch.undo()
    return results


@pytest.mark.parametrize(
    ("refine", "check"), [(False, None), (True, None), (True, 5)], ids=["plain", "refined", "5"]
)
def test_compiled_and_public_osqp_give_the_same_steps(refine, check, monkeypatch):
    """The obstacle scenario, 15 steps, both ways: identical commands, plans and
    iterations (the refined settings run the continuation with changed settings too, and
    with ``refine_check_termination`` 5 its check interval must be restored after it)."""
    scenario = load_scenario("obstacle")
    c = scenario.controller
    solver = replace(
        c.solver,
        refine_eps_rel=c.solver.refine_eps_rel if refine else 0.0,
        refine_check_termination=check,
    )
    scenario = replace(scenario, controller=replace(c, solver=solver), duration=15 * c.mpc.dt)
    compiled = _run(scenario, False, monkeypatch)
    public = _run(scenario, True, monkeypatch)
    assert len(compiled) == len(public) == 15
    for a, b in zip(compiled, public, strict=True):
        assert a.status == b.status and a.qp_iterations == b.qp_iterations
        np.testing.assert_array_equal(a.command, b.command)
        np.testing.assert_array_equal(a.plan_states, b.plan_states)

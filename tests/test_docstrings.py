"""Every public class and function of the library has a docstring naming its parameters.

Modelled on python-control's ``control/tests/docstrings_test.py``. The library is
``sqp_formation`` and the math it builds on, ``linearize`` (``sims`` is the application).
The names checked are what the packages' ``__all__`` export plus the public names (no
leading underscore) that each public module of the two packages defines. A function's
docstring must name each of its parameters, either as a numpydoc entry (a line
``name : ...``, or ``a, b : ...`` for several) or as a literal (````name````) in its
text. A class is checked on its docstring, its ``__init__`` parameters (for a dataclass:
its fields, as entries under ``Attributes`` or ``Parameters``), and its own public
methods and properties.
"""

import dataclasses
import enum
import importlib
import inspect
import pkgutil
import re

import pytest

import linearize
import sqp_formation

PACKAGES = (sqp_formation, linearize)

# TEMPORARY (issue 15): names in files others are rewriting (the controller, the QP and its
# OSQP back-end, the terms, the drivers, the reference, truth, the Crazyflie package) whose
# docstrings do not pass yet; /work/notes/docstring-failures.md lists them by file. Only
# names in files the docs helper may not edit belong here; the lead empties it.
# Entries are "module.qualname" (no docstring) or "module.qualname(parameter)"; a module
# that fails to import is "module: import failed".
KNOWN_MISSING: frozenset[str] = frozenset(
    {
        # sqp_formation/controller.py
        "sqp_formation.controller.SQPController.clip(states)",
        "sqp_formation.controller.SQPController.clip(w)",
        "sqp_formation.controller.SQPController.convexify(gathered)",
        "sqp_formation.controller.SQPController.convexify(state)",
        "sqp_formation.controller.SQPController.convexify(trust_scale)",
        "sqp_formation.controller.SQPController.convexify(wbar)",
        "sqp_formation.controller.SQPController.convexify(xbar)",
        "sqp_formation.controller.SQPController.flown(reroll)",
        "sqp_formation.controller.SQPController.flown(w)",
        "sqp_formation.controller.SQPController.iterate(result)",
        "sqp_formation.controller.SQPController.linearise(formation)",
        "sqp_formation.controller.SQPController.linearise(state)",
        "sqp_formation.controller.SQPController.linearise(wbar)",
        "sqp_formation.controller.SQPController.linearise(xbar)",
        "sqp_formation.controller.SQPController.merit(W)",
        "sqp_formation.controller.SQPController.merit(X)",
        "sqp_formation.controller.SQPController.merit(gathered)",
        "sqp_formation.controller.SQPController.merit(sub)",
        "sqp_formation.controller.SQPController.solve_subproblem(state)",
        "sqp_formation.controller.SQPController.start_point(hold)",
        "sqp_formation.controller.SQPController.subproblem(k)",
        "sqp_formation.controller.SQPController.subproblem(messages)",
        "sqp_formation.controller.SQPController.subproblem(obstacles)",
        "sqp_formation.controller.SQPController.subproblem(state)",
        "sqp_formation.controller.SQPController.warm_start(cold)",
        "sqp_formation.controller.SQPController.warm_start(wbar)",
        "sqp_formation.controller.SQPController.warm_start(xbar)",
        # sqp_formation/drivers/base.py
        "sqp_formation.drivers.base.Drive.of(inputs)",
        "sqp_formation.drivers.base.Drive.of(recovered)",
        "sqp_formation.drivers.base.Drive.of(solution)",
        "sqp_formation.drivers.base.Drive.of(states)",
        "sqp_formation.drivers.base.Drive.of(status)",
        "sqp_formation.drivers.base.Operations(args)",
        "sqp_formation.drivers.base.Operations(kwargs)",
        "sqp_formation.drivers.base.Operations.clip(reroll)",
        "sqp_formation.drivers.base.Operations.clip(states)",
        "sqp_formation.drivers.base.Operations.clip(w)",
        "sqp_formation.drivers.base.Operations.convexify(inputs)",
        "sqp_formation.drivers.base.Operations.convexify(state)",
        "sqp_formation.drivers.base.Operations.convexify(trust_scale)",
        "sqp_formation.drivers.base.Operations.convexify(wbar)",
        "sqp_formation.drivers.base.Operations.convexify(xbar)",
        "sqp_formation.drivers.base.Operations.flown(reroll)",
        "sqp_formation.drivers.base.Operations.iterate(result)",
        "sqp_formation.drivers.base.Operations.merit(gathered)",
        "sqp_formation.drivers.base.Operations.merit(inputs)",
        "sqp_formation.drivers.base.Operations.merit(states)",
        "sqp_formation.drivers.base.Operations.merit(sub)",
        "sqp_formation.drivers.base.Operations.solve_subproblem(state)",
        "sqp_formation.drivers.base.Operations.start_point(hold)",
        "sqp_formation.drivers.base.Operations.warm_start(cold)",
        "sqp_formation.drivers.base.Operations.warm_start(wbar)",
        "sqp_formation.drivers.base.Operations.warm_start(xbar)",
        "sqp_formation.drivers.base.Tally.solve(ops)",
        "sqp_formation.drivers.base.Tally.solve(state)",
        "sqp_formation.drivers.base.Tally.solve(sub)",
        "sqp_formation.drivers.base.Tally.solve(warm)",
        # sqp_formation/drivers/real_time.py
        "sqp_formation.drivers.real_time.RealTimeIteration.drive(gathered)",
        "sqp_formation.drivers.real_time.RealTimeIteration.drive(ops)",
        "sqp_formation.drivers.real_time.RealTimeIteration.drive(state)",
        "sqp_formation.drivers.real_time.RealTimeIteration.drive(wbar)",
        "sqp_formation.drivers.real_time.RealTimeIteration.drive(xbar)",
        # sqp_formation/drivers/strategies.py
        "sqp_formation.drivers.strategies.HoldCheck.erratic(w)",
        "sqp_formation.drivers.strategies.HoldCheck.start(gathered)",
        "sqp_formation.drivers.strategies.HoldCheck.start(ops)",
        "sqp_formation.drivers.strategies.HoldCheck.start(state)",
        "sqp_formation.drivers.strategies.HoldCheck.start(warm)",
        "sqp_formation.drivers.strategies.HoldCheck.start(wbar)",
        "sqp_formation.drivers.strategies.HoldCheck.start(xbar)",
        "sqp_formation.drivers.strategies.HoldStillRecovery.applies(ops)",
        "sqp_formation.drivers.strategies.HoldStillRecovery.applies(recovered)",
        "sqp_formation.drivers.strategies.HoldStillRecovery.restart(ops)",
        "sqp_formation.drivers.strategies.NoHoldCheck.start(gathered)",
        "sqp_formation.drivers.strategies.NoHoldCheck.start(ops)",
        "sqp_formation.drivers.strategies.NoHoldCheck.start(state)",
        "sqp_formation.drivers.strategies.NoHoldCheck.start(warm)",
        "sqp_formation.drivers.strategies.NoHoldCheck.start(wbar)",
        "sqp_formation.drivers.strategies.NoHoldCheck.start(xbar)",
        # sqp_formation/drivers/trust_region.py
        "sqp_formation.drivers.trust_region.TrustRegionSQP.drive(gathered)",
        "sqp_formation.drivers.trust_region.TrustRegionSQP.drive(ops)",
        "sqp_formation.drivers.trust_region.TrustRegionSQP.drive(state)",
        "sqp_formation.drivers.trust_region.TrustRegionSQP.drive(wbar)",
        "sqp_formation.drivers.trust_region.TrustRegionSQP.drive(xbar)",
        # sqp_formation/mpc_qp.py
        "sqp_formation.mpc_qp.HalfPlaneBlock(name)",
        "sqp_formation.mpc_qp.HalfPlaneBlock(relaxation)",
        "sqp_formation.mpc_qp.HalfPlaneBlock(slots)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.matvec(z)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.shifted(offset)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write(sub)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_cost(goal)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_cost(last_input)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_dynamics(A)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_dynamics(B)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_dynamics(c)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_halfplanes(active)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_halfplanes(name)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_halfplanes(normal)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_halfplanes(offset)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_halfplanes(price)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_initial_state(q0)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_input_bounds(lower)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_input_bounds(upper)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_speed_polygon(bound)",
        "sqp_formation.mpc_qp.MPCQuadraticProgram.write_speed_polygon(normals)",
        # sqp_formation/osqp_backend.py
        "sqp_formation.osqp_backend.OSQPBackend(qp)",
        "sqp_formation.osqp_backend.OSQPBackend(settings)",
        "sqp_formation.osqp_backend.OSQPBackend.solve(warm_y)",
        "sqp_formation.osqp_backend.check_solution(iterations)",
        "sqp_formation.osqp_backend.check_solution(qp)",
        "sqp_formation.osqp_backend.check_solution(settings)",
        "sqp_formation.osqp_backend.check_solution(solve_time)",
        "sqp_formation.osqp_backend.check_solution(solver_time)",
        "sqp_formation.osqp_backend.check_solution(status)",
        "sqp_formation.osqp_backend.check_solution(x)",
        "sqp_formation.osqp_backend.check_solution(y)",
        "sqp_formation.osqp_backend.map_status(status_val)",
        # sqp_formation/reference/transcriptions.py
        "sqp_formation.reference.transcriptions.SingleShooting.dynamics(z)",
        "sqp_formation.reference.transcriptions.SingleShooting.dynamics_jacobian(z)",
        # sqp_formation/runtime/agent.py
        "sqp_formation.runtime.agent.AgentConfig(predict_state)",
        # sqp_formation/terms/base.py
        "sqp_formation.terms.base.StructureBuilder(polar)",
        "sqp_formation.terms.base.StructureBuilder.add_formation(band)",
        "sqp_formation.terms.base.StructureBuilder.add_formation(slots)",
        "sqp_formation.terms.base.StructureBuilder.add_gauss_newton(blocks)",
        "sqp_formation.terms.base.StructureBuilder.add_halfplanes(name)",
        "sqp_formation.terms.base.assemble(terms)",
        "sqp_formation.terms.base.declare_all(polar)",
        # sqp_formation/terms/bounds.py
        "sqp_formation.terms.bounds.InputBounds.contribute(parts)",
        "sqp_formation.terms.bounds.InputBounds.contribute(point)",
        "sqp_formation.terms.bounds.TrustRegion.contribute(parts)",
        "sqp_formation.terms.bounds.TrustRegion.contribute(point)",
        # sqp_formation/terms/formation.py
        "sqp_formation.terms.formation.FormationTerms.contribute(parts)",
        "sqp_formation.terms.formation.FormationTerms.contribute(point)",
        "sqp_formation.terms.formation.FormationTerms.declare(builder)",
        "sqp_formation.terms.formation.formation_blocks(nx)",
        "sqp_formation.terms.formation.formation_blocks(slots)",
        # sqp_formation/terms/halfplanes.py
        "sqp_formation.terms.halfplanes.ObstacleHalfPlanes.contribute(parts)",
        "sqp_formation.terms.halfplanes.ObstacleHalfPlanes.contribute(point)",
        "sqp_formation.terms.halfplanes.ObstacleHalfPlanes.declare(builder)",
        "sqp_formation.terms.halfplanes.RobotHalfPlanes.contribute(parts)",
        "sqp_formation.terms.halfplanes.RobotHalfPlanes.contribute(point)",
        "sqp_formation.terms.halfplanes.RobotHalfPlanes.declare(builder)",
        # sqp_formation/terms/polar.py
        "sqp_formation.terms.polar.PolarInputCosts.contribute(parts)",
        "sqp_formation.terms.polar.PolarInputCosts.contribute(point)",
        "sqp_formation.terms.polar.PolarInputCosts.declare(builder)",
        "sqp_formation.terms.polar.RestDamping.contribute(parts)",
        "sqp_formation.terms.polar.RestDamping.contribute(point)",
        "sqp_formation.terms.polar.RestDamping.declare(builder)",
        # sqp_formation/terms/speed.py
        "sqp_formation.terms.speed.SpeedPolygon.contribute(parts)",
        "sqp_formation.terms.speed.SpeedPolygon.contribute(point)",
        # sqp_formation/terms/tracking.py
        "sqp_formation.terms.tracking.Tracking.contribute(parts)",
        "sqp_formation.terms.tracking.Tracking.contribute(point)",
        # sqp_formation/truth.py
        "sqp_formation.truth.slack_weight(relaxation)",
    }
)


def _public_modules(problems: list[str]):
    for package in PACKAGES:
        yield package
        for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
            if any(part.startswith("_") for part in info.name.split(".")):
                continue
            try:
                yield importlib.import_module(info.name)
            except ImportError:
                problems.append(f"{info.name}: import failed")


def _documents(doc: str, name: str) -> bool:
    """Whether ``doc`` names the parameter ``name`` (numpydoc entry or ````name````)."""
    bare = name.lstrip("*")
    other = r"(\*{0,2}\w+|\.{3})"  # another name of the entry, or "..."
    entry = rf"^\s*({other}, )*\*{{0,2}}{re.escape(bare)}(, {other})* :"
    if re.search(entry, doc, flags=re.MULTILINE):
        return True
    return f"``{bare}``" in doc or f"``{name}``" in doc


def _parameters(func, skip_first: bool) -> list[str]:
    try:
        signature = inspect.signature(func)
    except (TypeError, ValueError):
        return []
    names = []
    for i, (name, par) in enumerate(signature.parameters.items()):
        if (skip_first and i == 0) or name.startswith("_"):
            continue
        if par.kind is inspect.Parameter.VAR_POSITIONAL:
            name = "*" + name
        elif par.kind is inspect.Parameter.VAR_KEYWORD:
            name = "**" + name
        names.append(name)
    return names


def _check_function(label: str, func, skip_first: bool, problems: list[str]) -> None:
    doc = inspect.getdoc(func)
    if not doc:
        problems.append(label)
        return
    for name in _parameters(func, skip_first):
        if not _documents(doc, name):
            problems.append(f"{label}({name.lstrip('*')})")


def _check_class(label: str, cls, problems: list[str]) -> None:
    doc = cls.__doc__ if "__doc__" in cls.__dict__ else None
    doc = inspect.cleandoc(doc) if doc else ""
    if not doc:
        problems.append(label)
    if issubclass(cls, enum.Enum):
        parameters = []
    elif dataclasses.is_dataclass(cls):
        parameters = [f.name for f in dataclasses.fields(cls) if f.init and f.name[0] != "_"]
    elif "__init__" in cls.__dict__:
        parameters = _parameters(cls.__init__, skip_first=True)
    else:
        parameters = []
    init_doc = inspect.getdoc(cls.__dict__["__init__"]) if "__init__" in cls.__dict__ else None
    for name in parameters:
        if doc and not _documents(doc, name) and not (init_doc and _documents(init_doc, name)):
            problems.append(f"{label}({name.lstrip('*')})")
    for name, member in cls.__dict__.items():
        if name.startswith("_"):
            continue
        if isinstance(member, property):
            if not (member.fget and member.fget.__doc__):
                problems.append(f"{label}.{name}")
        elif isinstance(member, classmethod | staticmethod):
            _check_function(
                f"{label}.{name}", member.__func__, isinstance(member, classmethod), problems
            )
        elif inspect.isfunction(member):
            _check_function(f"{label}.{name}", member, True, problems)


def _problems() -> list[str]:
    seen: set[int] = set()
    problems: list[str] = []
    for module in _public_modules(problems):
        if module in PACKAGES:
            names = list(module.__all__)
        else:
            names = [n for n in vars(module) if not n.startswith("_")]
        for name in names:
            obj = getattr(module, name)
            if not (inspect.isclass(obj) or inspect.isfunction(obj)) or id(obj) in seen:
                continue
            home = getattr(obj, "__module__", "") or ""
            if module not in PACKAGES and home != module.__name__:
                continue  # imported from elsewhere: checked where it is defined
            seen.add(id(obj))
            label = f"{home}.{obj.__qualname__}"
            if inspect.isclass(obj):
                _check_class(label, obj, problems)
            else:
                _check_function(label, obj, False, problems)
    return sorted(problems)


def test_every_public_name_has_a_docstring_naming_its_parameters():
    missing = [p for p in _problems() if p not in KNOWN_MISSING]
    assert not missing, "undocumented (add a docstring or name the parameter):\n" + "\n".join(
        missing
    )


def test_known_missing_lists_only_names_that_still_fail():
    stale = sorted(KNOWN_MISSING - set(_problems()))
    assert not stale, "documented now, remove from KNOWN_MISSING:\n" + "\n".join(stale)


def test_known_missing_is_empty():
    if KNOWN_MISSING:
        pytest.xfail(
            f"{len(KNOWN_MISSING)} names in files being rewritten are still undocumented: "
            + ", ".join(sorted(KNOWN_MISSING))
        )

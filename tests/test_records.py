"""``records.fast_init``: the per-step records are the same frozen dataclasses as before."""

import dataclasses
import pickle

import numpy as np
import pytest

from sqp_formation.osqp_backend import QPSolution
from sqp_formation.records import fast_init
from sqp_formation.results import StepResult
from sqp_formation.status import SolveStatus


def _plain_twin(cls):
    """The same dataclass without ``fast_init``: the reference for the generated init."""
    return dataclasses.make_dataclass(
        cls.__name__, [(f.name, f.type, f) for f in dataclasses.fields(cls)], frozen=True
    )


def _fields(record) -> dict:
    return {f.name: getattr(record, f.name) for f in dataclasses.fields(record)}


def _solution() -> QPSolution:
    return QPSolution(SolveStatus.SOLVED, np.ones(3), np.zeros(2), 7, 1e-3, 9e-4, 1e-6)


def test_a_fast_record_holds_what_the_plain_dataclass_holds():
    fast = _fields(_solution())
    plain = _fields(_plain_twin(QPSolution)(**fast))
    assert list(fast) == list(plain)
    assert all(np.array_equal(fast[name], plain[name]) for name in fast)
    required = dict(command=np.zeros(3), plan_states=np.zeros((2, 3)))
    required.update(plan_inputs=np.zeros((1, 3)), status=SolveStatus.SOLVED, fallback=None)
    required.update(qp_iterations=1, sqp_iterations=1, step_time=0.0, solver_time=0.0)
    required.update(solve_time=0.0)
    result, twin = StepResult(**required), _plain_twin(StepResult)(**required)
    assert repr(result).split("(", 1)[1] == repr(twin).split("(", 1)[1]  # every default
    assert result.violations == {} and result.violations is not StepResult(**required).violations


def test_a_fast_record_stays_frozen_replaceable_and_picklable():
    solution = _solution()
    with pytest.raises(dataclasses.FrozenInstanceError):
        solution.iterations = 3
    changed = dataclasses.replace(solution, iterations=3)
    assert changed.iterations == 3 and changed.x is solution.x
    back = pickle.loads(pickle.dumps(solution))
    assert back.status is SolveStatus.SOLVED and np.array_equal(back.x, solution.x)
    with pytest.raises(TypeError, match="missing 1 required positional argument"):
        QPSolution(SolveStatus.SOLVED, np.ones(3), np.zeros(2), 7, 1e-3, 9e-4)


def test_fast_init_refuses_what_it_could_not_reproduce():
    @dataclasses.dataclass(frozen=True)
    class Checked:
        x: float

        def __post_init__(self):
            pass

    @dataclasses.dataclass(frozen=True)
    class Derived:
        x: float
        y: float = dataclasses.field(init=False, default=0.0)

    for cls in (Checked, Derived, int):
        with pytest.raises(TypeError):
            fast_init(cls)

"""The control step's shape, read from the source (nothing is imported).

The SQP mode (``SQPConfig.mode``: real-time iteration or trust-region SQP) is a choice of
driver: only ``sqp_formation/drivers/`` may decide anything by it; elsewhere it is only
validated (``config.py``, a call, not a comparison) or used to look the driver up
(``DRIVERS[config.sqp.mode]``).
And ``SQPController.step`` stays short enough to read on one screen.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODES = {"rti", "converged"}


def _mode_tests(source: str) -> list[int]:
    """Lines of ``source`` that compare something with an SQP mode name, or compare a
    ``.sqp.mode`` / ``SQPConfig``-style ``mode`` read off an ``sqp`` object."""
    lines = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.Compare):
            continue
        operands = [node.left, *node.comparators]
        named = any(isinstance(o, ast.Constant) and o.value in MODES for o in operands)
        read = any(
            isinstance(o, ast.Attribute)
            and o.attr == "mode"
            and (
                (isinstance(o.value, ast.Attribute) and o.value.attr == "sqp")
                or (isinstance(o.value, ast.Name) and o.value.id == "sqp")
            )
            for o in operands
        )
        if named or read:
            lines.append(node.lineno)
    return lines


def _outside_the_drivers(root: Path) -> dict[str, list[int]]:
    found = {}
    for path in sorted((root / "sqp_formation").rglob("*.py")):
        relative = path.relative_to(root).as_posix()
        if relative.startswith("sqp_formation/drivers/"):
            continue
        lines = _mode_tests(path.read_text())
        if lines:
            found[relative] = lines
    return found


def test_only_the_drivers_decide_by_the_sqp_mode():
    assert _outside_the_drivers(ROOT) == {}


def test_the_mode_check_catches_a_planted_test(tmp_path):
    package = tmp_path / "sqp_formation"
    package.mkdir()
    (package / "planted.py").write_text(
        "def f(config, sqp):\n"
        "    if config.sqp.mode == 'rti':\n"
        "        return 1\n"
        "    return 2 if sqp.mode != 'x' else 'converged' == config.other\n"
    )
    (package / "fine.py").write_text("def g(avoidance):\n    return avoidance.mode == 'off'\n")
    assert _outside_the_drivers(tmp_path) == {"sqp_formation/planted.py": [2, 4, 4]}


def test_the_control_step_fits_on_a_screen():
    tree = ast.parse((ROOT / "sqp_formation" / "controller.py").read_text())
    (step,) = [
        node for node in ast.walk(tree) if isinstance(node, ast.FunctionDef) and node.name == "step"
    ]
    assert step.end_lineno - step.lineno + 1 <= 40

"""docs/configuration.md lists every configuration key with the default the code has.

The keys and defaults come from the dataclasses of ``sqp_formation.config`` (walked from
``ControllerConfig()``), spelled as a scenario file's ``[controller]`` table and ``--set``
spell them: ``MPCConfig``'s fields at the top level, the other sections as ``section.key``
(``relaxation.<class>.key`` for the relaxations). A row of the document is a table row whose
first cell is one key in backticks and whose third cell is its default as a TOML value in
backticks (``none`` for None).
"""

import dataclasses
import inspect
import re
import tomllib
from pathlib import Path

import pytest

from sqp_formation import config as config_module
from sqp_formation.config import ControllerConfig

DOC = Path(__file__).resolve().parent.parent / "docs" / "configuration.md"
ROW = re.compile(r"^\|\s*`(?P<key>[a-z_][a-z0-9_.]*)`\s*\|(?P<cells>.*)\|\s*$")


def _code_defaults() -> tuple[dict[str, object], set[type]]:
    """Every leaf key of the default ``ControllerConfig`` and its value; the classes seen."""
    keys: dict[str, object] = {}
    classes: set[type] = set()

    def walk(section, prefix: str) -> None:
        classes.add(type(section))
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, "" if f.name == "mpc" else f"{prefix}{f.name}.")
            else:
                keys[prefix + f.name] = value

    walk(ControllerConfig(), "")
    return keys, classes


def _doc_defaults() -> dict[str, str]:
    """Key -> the default cell's text, for every key row of docs/configuration.md."""
    rows: dict[str, str] = {}
    for line in DOC.read_text(encoding="utf-8").splitlines():
        match = ROW.match(line)
        if not match:
            continue
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", match["cells"])]
        key = match["key"]
        assert key not in rows, f"docs/configuration.md: {key} is listed twice"
        assert len(cells) >= 4, f"docs/configuration.md: {key}: expected key, type, default, ..."
        rows[key] = cells[1]
    return rows


def _parse(cell: str, key: str):
    match = re.fullmatch(r"`(.+)`", cell)
    assert match, f"docs/configuration.md: {key}: default {cell!r} is not in backticks"
    text = match[1]
    if text == "none":
        return None
    return tomllib.loads(f"value = {text}")["value"]


def _same(documented, actual) -> bool:
    if isinstance(actual, tuple | list):
        return (
            isinstance(documented, list)
            and len(documented) == len(actual)
            and all(_same(d, a) for d, a in zip(documented, actual, strict=True))
        )
    if isinstance(actual, bool) or isinstance(documented, bool):
        return type(documented) is type(actual) and documented == actual
    if actual is None or isinstance(actual, str):
        return documented == actual
    return isinstance(documented, int | float) and documented == actual


def test_every_config_dataclass_is_reachable_from_controller_config():
    _, seen = _code_defaults()
    defined = {
        cls
        for _, cls in inspect.getmembers(config_module, inspect.isclass)
        if dataclasses.is_dataclass(cls) and cls.__module__ == config_module.__name__
    }
    assert defined - seen == set(), "config dataclasses the key walk does not reach"


def test_every_key_is_documented_with_its_default():
    code, _ = _code_defaults()
    doc = _doc_defaults()
    missing = sorted(set(code) - set(doc))
    assert not missing, f"docs/configuration.md lacks: {', '.join(missing)}"
    wrong = [
        f"{key}: documented {doc[key]}, the code has {code[key]!r}"
        for key in code
        if not _same(_parse(doc[key], key), code[key])
    ]
    assert not wrong, "docs/configuration.md defaults differ:\n" + "\n".join(wrong)


def test_no_documented_key_is_unknown():
    code, _ = _code_defaults()
    stale = sorted(set(_doc_defaults()) - set(code))
    assert not stale, f"docs/configuration.md lists keys the code does not have: {stale}"


@pytest.mark.parametrize(
    ("documented", "actual", "same"),
    [
        ("`0.2`", 0.2, True),
        ("`1e-3`", 0.001, True),
        ("`2000`", 2000.0, True),
        ("`0.3`", 0.2, False),
        ("`true`", True, True),
        ("`1`", True, False),
        ("`none`", None, True),
        ('`"soft"`', "soft", True),
        ('`"hard"`', "soft", False),
        ("`[10.0, 10.0, 0.1]`", (10.0, 10.0, 0.1), True),
        ("`[10.0, 10.0]`", (10.0, 10.0, 0.1), False),
    ],
)
def test_the_comparison_itself_can_fail(documented, actual, same):
    assert _same(_parse(documented, "key"), actual) is same

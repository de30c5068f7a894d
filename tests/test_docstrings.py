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

# Names whose docstrings may stay incomplete for a while (a file being rewritten by someone
# else); empty now, and test_known_missing_is_empty says so. Entries are "module.qualname"
# (no docstring) or "module.qualname(parameter)"; a module that fails to import is
# "module: import failed".
KNOWN_MISSING: frozenset[str] = frozenset()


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


def _inherited_docs(cls, name: str) -> list[str]:
    """Docstrings of the methods ``name`` that ``cls``'s bases define: a method that
    implements a documented interface (``Term.contribute``, a driver protocol) is
    documented by it, as numpydoc's docstring inheritance has it."""
    docs = []
    for base in cls.__mro__[1:]:
        member = base.__dict__.get(name)
        if inspect.isfunction(member) and member.__doc__:
            docs.append(inspect.cleandoc(member.__doc__))
    return docs


def _check_function(label: str, func, skip_first: bool, problems: list[str], owner=None) -> None:
    doc = func.__doc__ and inspect.cleandoc(func.__doc__)
    if not doc:
        problems.append(label)
        return
    inherited = _inherited_docs(owner, func.__name__) if owner is not None else []
    for name in _parameters(func, skip_first):
        if not any(_documents(d, name) for d in (doc, *inherited)):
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
    elif "__init__" in cls.__dict__ and not getattr(cls, "_is_protocol", False):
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
            _check_function(f"{label}.{name}", member, True, problems, owner=cls)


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

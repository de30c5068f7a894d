"""Import layers and import cycles, read from the source (nothing is imported).

Every module of ``linearize``, ``sqp_formation`` and ``sims`` is parsed with ``ast``; each
import statement, function-local ones included (not those under ``if TYPE_CHECKING:``,
which never run), becomes an edge to the project module it loads: ``import a.b`` and
``from a import b`` load ``a.b`` when that is a module, ``from a import name`` loads the
package ``a`` itself. Asserted: no cycle among the modules of ``sqp_formation`` or of
``linearize``, and the layers ``sims -> sqp_formation -> linearize`` (``linearize``
imports neither of the others, ``sqp_formation`` nothing from ``sims``).

The project root is the working directory when it holds the packages (so the file can be
run against another checkout: ``cd /elsewhere && python -m pytest /path/test_imports.py
--rootdir=/elsewhere``), else the directory above ``tests/``.
"""

import ast
from functools import cache
from pathlib import Path

PACKAGES = ("linearize", "sqp_formation", "sims")
LAYER = {"linearize": 0, "sqp_formation": 1, "sims": 2}  # may import only lower layers


def _root() -> Path:
    for candidate in (Path.cwd(), Path(__file__).resolve().parents[1]):
        if all((candidate / p / "__init__.py").is_file() for p in PACKAGES):
            return candidate
    raise FileNotFoundError(f"no checkout with {PACKAGES} at {Path.cwd()} or above tests/")


def _modules(root: Path) -> dict[str, Path]:
    """Module name -> file, for every module of the project's packages."""
    out = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of import nodes under ``if TYPE_CHECKING:`` (or ``typing.TYPE_CHECKING``)."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            test = node.test
            name = test.id if isinstance(test, ast.Name) else getattr(test, "attr", None)
            if name == "TYPE_CHECKING":
                for inner in node.body:
                    skip.update(id(n) for n in ast.walk(inner))
    return skip


def _edges(root: Path, modules: dict[str, Path]) -> list[tuple[str, str, str]]:
    """(importer, imported, "file:line") for every import of a project module."""
    edges = []

    def known(name: str) -> str | None:  # the longest project module ``name`` loads
        parts = name.split(".")
        for i in range(len(parts), 0, -1):
            if ".".join(parts[:i]) in modules:
                return ".".join(parts[:i])
        return None

    for module, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        skip = _type_checking_only(tree)
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(tree):
            if id(node) in skip or not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            if isinstance(node, ast.Import):
                targets = [known(alias.name) for alias in node.names]
            else:
                targets = []
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                for alias in node.names:
                    sub = f"{source}.{alias.name}"
                    targets.append(sub if sub in modules else known(source))
            where = f"{path.relative_to(root)}:{node.lineno}"
            for target in targets:
                if target is not None and target != module:
                    edges.append((module, target, where))
    return edges


def _cycles(nodes: set[str], edges) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    graph: dict[str, set[str]] = {n: set() for n in nodes}
    for a, b, _ in edges:
        if a in nodes and b in nodes:
            graph[a].add(b)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _describe(component: list[str], edges) -> str:
    inside = set(component)
    lines = [f"{a} -> {b} ({where})" for a, b, where in edges if a in inside and b in inside]
    return "cycle among " + ", ".join(component) + ":\n    " + "\n    ".join(sorted(set(lines)))


@cache
def _graph():
    root = _root()
    modules = _modules(root)
    return modules, _edges(root, modules)


def test_the_graph_sees_every_package_and_function_local_imports():
    modules, edges = _graph()
    assert {m.split(".")[0] for m in modules} == set(PACKAGES)
    assert len(modules) > 30 and len(edges) > 100
    # sims.cli imports the simulator inside a function: such imports are edges too
    assert any(a.startswith("sims.") and b.startswith("sqp_formation") for a, b, _ in edges)


def test_no_import_cycle_in_sqp_formation_or_linearize():
    modules, edges = _graph()
    problems = []
    for package in ("sqp_formation", "linearize"):
        nodes = {m for m in modules if m.split(".")[0] == package}
        problems += [_describe(c, edges) for c in _cycles(nodes, edges)]
    assert not problems, "\n".join(problems)


def test_imports_follow_the_layers_sims_sqp_formation_linearize():
    _, edges = _graph()
    against = sorted(
        f"{a} -> {b} ({where})"
        for a, b, where in edges
        if LAYER[b.split(".")[0]] > LAYER[a.split(".")[0]]
    )
    assert not against, "imports against the layer order:\n    " + "\n    ".join(against)


def test_the_checks_catch_a_planted_cycle_and_an_upward_import(tmp_path):
    files = {
        "linearize/__init__.py": "",
        "linearize/maths.py": "def f():\n    from sims import tool  # upward, function-local\n",
        "sqp_formation/__init__.py": "from sqp_formation.a import A\n",
        "sqp_formation/a.py": "from .b import B\nA = 1\n",
        "sqp_formation/b.py": "def g():\n    from sqp_formation import A\nB = 2\n",
        "sqp_formation/c.py": (
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import sims.tool\n"
        ),
        "sims/__init__.py": "",
        "sims/tool.py": "import sqp_formation.a\nimport numpy\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    modules = _modules(tmp_path)
    edges = _edges(tmp_path, modules)
    pairs = {(a, b) for a, b, _ in edges}
    assert pairs == {
        ("linearize.maths", "sims.tool"),
        ("sqp_formation", "sqp_formation.a"),
        ("sqp_formation.a", "sqp_formation.b"),
        ("sqp_formation.b", "sqp_formation"),  # a name from the package's __init__
        ("sims.tool", "sqp_formation.a"),
    }
    nodes = {m for m in modules if m.startswith("sqp_formation")}
    assert _cycles(nodes, edges) == [["sqp_formation", "sqp_formation.a", "sqp_formation.b"]]
    against = [(a, b) for a, b, _ in edges if LAYER[b.split(".")[0]] > LAYER[a.split(".")[0]]]
    assert against == [("linearize.maths", "sims.tool")]


# files still importing another package's private module, each waiting for its owner to
# switch to sqp_formation._compiled (notes/requests.md); the lead empties it
PENDING_PRIVATE: frozenset[str] = frozenset()


def _private_imports() -> dict[str, list[str]]:
    """file -> the other packages' private modules it imports (``a._b``, any depth)."""
    root = _root()
    out: dict[str, list[str]] = {}
    for path in _modules(root).values():
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top, *rest = name.split(".")
                if top not in PACKAGES and any(part.startswith("_") for part in rest):
                    out.setdefault(str(path.relative_to(root)), []).append(
                        f"{name} (line {node.lineno})"
                    )
    return out


def test_private_modules_of_other_packages_are_imported_only_in_compiled():
    found = _private_imports()
    elsewhere = {f: names for f, names in found.items() if f != "sqp_formation/_compiled.py"}
    unexpected = {f: n for f, n in elsewhere.items() if f not in PENDING_PRIVATE}
    assert not unexpected, f"private imports outside sqp_formation/_compiled.py: {unexpected}"
    stale = sorted(PENDING_PRIVATE - set(elsewhere))
    assert not stale, f"no private import left: remove from PENDING_PRIVATE: {stale}"

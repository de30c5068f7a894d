"""The README's promises: its Python example runs as written, its Quickstart's commands are
Makefile targets, it stays short, and its links and those of docs/ lead somewhere.
"""

import json
import re
import shlex
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
MAX_LINES = 250
FENCE = re.compile(r"^```(?P<lang>\S*)\n(?P<body>.*?)^```$", re.MULTILINE | re.DOTALL)
LINK = re.compile(r"!?\[[^\]]*\]\((?P<target>[^)\s]+)\)")
HEADING = re.compile(r"^#{1,6} +(?P<text>.+?) *#*$", re.MULTILINE)


def _blocks(text: str, lang: str) -> list[str]:
    return [m["body"] for m in FENCE.finditer(text) if m["lang"] == lang]


def _section(text: str, title: str) -> str:
    match = re.search(rf"^## {re.escape(title)}\n(?P<body>.*?)(?=^## |\Z)", text, re.M | re.S)
    assert match, f"README.md has no '## {title}' section"
    return match["body"]


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*]", "", heading).strip().lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = FENCE.sub("", path.read_text(encoding="utf-8"))
    anchors: set[str] = set()
    for match in HEADING.finditer(text):
        slug, n = _slug(match["text"]), 1
        while slug in anchors:
            slug, n = f"{_slug(match['text'])}-{n}", n + 1
        anchors.add(slug)
    return anchors


def _documents() -> list[Path]:
    return [README, *sorted((ROOT / "docs").glob("*.md"))]


def test_readme_is_short():
    lines = README.read_text(encoding="utf-8").count("\n")
    assert lines <= MAX_LINES, f"README.md has {lines} lines; move detail to docs/"


def test_quickstart_is_make_demo_and_make_test_and_both_are_targets():
    quickstart = _blocks(_section(README.read_text(encoding="utf-8"), "Quickstart"), "sh")
    assert len(quickstart) == 1, "the Quickstart holds one sh block"
    commands = [line.split("#")[0].strip() for line in quickstart[0].splitlines()]
    assert [c for c in commands if c] == ["make demo", "make test"]
    makefile = (ROOT / "Makefile").read_text(encoding="utf-8")
    for target in ("demo", "test"):
        assert re.search(rf"^{target}:", makefile, re.M), f"Makefile has no target {target}"


def test_readme_install_table_names_every_extra():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text("utf-8"))["project"]
    named = set(re.findall(r"'\.\[(\w+)\]'", _section(README.read_text("utf-8"), "Install")))
    assert named == set(extras["optional-dependencies"]), "README's Install table and pyproject"


def test_readme_has_a_python_example():
    assert _blocks(README.read_text(encoding="utf-8"), "python")


@pytest.mark.parametrize("index", range(len(_blocks(README.read_text("utf-8"), "python"))))
def test_readme_python_example_runs_as_written(index, tmp_path, monkeypatch):
    code = _blocks(README.read_text(encoding="utf-8"), "python")[index]
    monkeypatch.chdir(tmp_path)
    exec(compile(code, f"README.md python block {index + 1}", "exec"), {"__name__": "__main__"})


def test_readme_cli_transcripts_are_what_the_cli_prints(capsys):
    """A ``$ sqp-formation ...`` block: the command, then exactly what it writes to stderr."""
    from sims.cli import main

    transcripts = [b for b in _blocks(README.read_text("utf-8"), "") if b.startswith("$ ")]
    assert transcripts, "README.md shows no CLI transcript"
    for block in transcripts:
        command, *expected = block.rstrip("\n").split("\n")
        argv = shlex.split(command.removeprefix("$ "))
        assert argv[0] == "sqp-formation"
        code = main(argv[1:])
        assert code == 2, f"{command}: exit status {code}"
        assert capsys.readouterr().err.splitlines() == expected


SHORT_FORMATION_RUN = """
name = "short"
duration = 0.6
[[robots]]
start = [-6.0, 0.2, 0.0]
goal = [6.0, 0.0, 0.0]
[[robots]]
start = [-6.5, -1.2, 0.0]
goal = [6.0, 1.0, 0.0]
[[robots]]
start = [-5.2, 1.4, 0.0]
goal = [6.0, -1.0, 0.0]
[[obstacles]]
position = [0.0, 0.3]
radius = 0.6
[formation]
shape = "triangle"
scale = 2.0
goal = [6.0, 0.0]
"""


def _table_keys(path: Path, title: str) -> set[str]:
    """The backticked names in the first cells of the table under ``## title``."""
    text = path.read_text(encoding="utf-8")
    section = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert section, f"{path.name} has no '## {title}' section"
    rows = [line.split("|")[1] for line in section[1].splitlines() if line.startswith("| `")]
    return {key for cell in rows for key in re.findall(r"`([a-z_0-9]+)`", cell)}


def test_cli_doc_lists_every_key_of_run_json(tmp_path, capsys):
    from sims.cli import main

    scenario, out = tmp_path / "short.toml", tmp_path / "short.json"
    scenario.write_text(SHORT_FORMATION_RUN, encoding="utf-8")
    assert main(["run", str(scenario), "--json", str(out)]) == 0
    capsys.readouterr()
    keys = set(json.loads(out.read_text(encoding="utf-8")))
    documented = _table_keys(ROOT / "docs" / "cli.md", "Output (`--json`)")
    assert keys - documented == set(), "docs/cli.md's Output table lacks these keys"
    assert documented - keys == set(), "docs/cli.md documents keys run --json no longer has"


def _commands(text: str) -> list[list[str]]:
    """The ``sqp-formation`` command lines of a shell text, without output-file options."""
    joined = text.replace("\\\n", " ").replace("$(BIN)/", "")
    out = []
    for line in joined.splitlines():
        words = shlex.split(line.split("|")[0])
        if not words or words[0] != "sqp-formation":
            continue
        keep, skip = [], False
        for word in words:
            if skip:
                skip = False
            elif word in ("--json", "--markdown", "--plot"):
                skip = True
            else:
                keep.append(word)
        out.append(keep)
    return out


def test_benchmarks_doc_lists_what_make_bench_runs():
    makefile = (ROOT / "Makefile").read_text("utf-8")
    recipe = re.search(r"^bench:.*?\n((?:\t.*\n)+)", makefile, re.M)
    assert recipe, "Makefile has no bench target"
    doc = _section_of(ROOT / "docs" / "benchmarks.md", "How they are produced")
    (block,) = _blocks(doc, "sh")
    assert _commands(block) == _commands(recipe[1])


def _section_of(path: Path, title: str) -> str:
    text = path.read_text(encoding="utf-8")
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert match, f"{path.name} has no '## {title}' section"
    return match[1]


def test_experiments_doc_lists_the_sweep_columns():
    from sims.sweep import COLUMNS

    text = (ROOT / "docs" / "experiments.md").read_text(encoding="utf-8")
    listed = re.search(r"Row columns: (.*?) \(", text, re.S)
    assert listed, "docs/experiments.md has no 'Row columns:' list"
    assert tuple(re.findall(r"`(\w+)`", listed[1])) == COLUMNS


@pytest.mark.parametrize("document", _documents(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_lead_to_files_and_headings(document):
    text = FENCE.sub("", document.read_text(encoding="utf-8"))
    text = re.sub(r"`[^`\n]*`", "", text)  # links inside inline code are not links
    broken = []
    for match in LINK.finditer(text):
        target = match["target"]
        if re.match(r"[a-z]+:", target):
            continue  # https:, mailto:
        path_part, _, anchor = target.partition("#")
        path = (document.parent / path_part).resolve() if path_part else document
        if not path.is_relative_to(ROOT):
            continue  # outside the repository (the thesis beside the checkout): not ours
        if not path.exists():
            broken.append(f"{target}: no such file")
            continue
        if anchor and path.suffix == ".md" and anchor not in _anchors(path):
            broken.append(f"{target}: no heading with anchor #{anchor}")
    assert not broken, f"{document.name}: broken links:\n" + "\n".join(broken)


@pytest.mark.parametrize("document", _documents(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_tests_named_in_the_docs_exist(document):
    """A figure's evidence is a test; ``tests/x.py::name`` or ``test_name`` must still exist."""
    text = document.read_text(encoding="utf-8")
    missing = []
    for match in re.finditer(r"(tests/\w+\.py)(?:::(\w+))?|`(test_\w+)`", text):
        path, name, bare = match.groups()
        if bare:
            sources = "".join(p.read_text("utf-8") for p in (ROOT / "tests").glob("*.py"))
            found = re.search(rf"^\s*def {bare}\(", sources, re.M)
        else:
            file = ROOT / path
            found = file.exists() and (
                name is None or re.search(rf"^\s*def {name}\(", file.read_text("utf-8"), re.M)
            )
        if not found:
            missing.append(match[0])
    assert not missing, f"{document.name} names tests that do not exist: {missing}"


@pytest.mark.parametrize(
    ("heading", "slug"),
    [
        ("Formations (thesis §3.1–3.2, §4.7)", "formations-thesis-3132-47"),
        ("QP coordinates (`solver.origin`)", "qp-coordinates-solverorigin"),
        (
            "The real-time iteration's accuracy settings",
            "the-real-time-iterations-accuracy-settings",
        ),
        ("`relaxation.<class>.urgency` (removed)", "relaxationclassurgency-removed"),
        ("`solver.refine_eps_rel`", "solverrefine_eps_rel"),
    ],
)
def test_slugs_are_githubs(heading, slug):
    assert _slug(heading) == slug

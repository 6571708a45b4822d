"""The package's shape, kept: no import circle, modules a reader can take in, a small top level,
and code and docs that say why rather than when."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("eha_hil", "sim_target")
MAX_LINES = 500
# A module over MAX_LINES says why in its docstring, in words this test can find.
LONG_REASON = re.compile(r"over 500 lines", re.I)
TOP_LEVEL_MAX = 9
DIARY = re.compile(r"\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth) round"
                   r"|\bissue [0-9]+", re.I)


def modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _imports(tree: ast.Module, package_init: bool):
    """The import statements of a module, at any depth, but for those that cannot run while
    the import graph is being built: under ``if TYPE_CHECKING:`` (never at run time), and in
    a package's own module ``__getattr__`` (PEP 562: it runs on the first use of a name, once
    the package is initialised, as eha_hil's public API is imported)."""
    todo: list[ast.AST] = [tree]
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif (isinstance(node, ast.If) and isinstance(node.test, ast.Name)
              and node.test.id == "TYPE_CHECKING"):
            todo.extend(node.orelse)
            continue
        elif (package_init and node in tree.body and isinstance(node, ast.FunctionDef)
              and node.name == "__getattr__"):
            continue
        todo.extend(ast.iter_child_nodes(node))


def import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the project modules it imports, at any depth of its code (an import inside a
    function closes a circle as surely as one at the top, once that function runs; but see
    :func:`_imports`). Importing ``a.b.c`` also runs the packages ``a`` and ``a.b``: they are
    edges too."""
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        targets: set[str] = set()
        for node in _imports(ast.parse(path.read_text(), str(path)), path.name == "__init__.py"):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = package[:len(package) - node.level + 1] if node.level else []
                module = ".".join(base + ([node.module] if node.module else []))
                # ``from pkg import sub`` imports the module pkg.sub; ``from pkg import name``,
                # pkg itself
                targets.update(f"{module}.{a.name}" if f"{module}.{a.name}" in mods else module
                               for a in node.names)
        edges = set()
        for target in targets:
            parts = target.split(".")
            prefixes = [".".join(parts[:i]) for i in range(1, len(parts) + 1)]
            prefixes = [p for p in prefixes if p in mods]
            if not prefixes:
                continue
            # the module named, even a package this one belongs to: an explicit import of it;
            # the packages above it run too, but one's own are running already
            edges.add(prefixes[-1])
            edges.update(p for p in prefixes[:-1] if not name.startswith(p + "."))
        edges.discard(name)
        graph[name] = edges
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_no_import_circle():
    graph = import_graph(modules())
    assert graph["eha_hil.runs.realtime_demo"] >= {"eha_hil.runs.common", "eha_hil.runs.live"}
    assert circles(graph) == []


def test_the_circle_finder_finds_a_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert circles(graph) == [["a", "b", "c"]]


def test_relative_and_function_level_imports_are_edges(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from . import b\n")
    (pkg / "b.py").write_text("from pkg.a import f\n")
    mods = {"pkg": pkg / "__init__.py", "pkg.a": pkg / "a.py", "pkg.b": pkg / "b.py"}
    graph = import_graph(mods)
    assert graph["pkg.a"] == {"pkg.b"} and graph["pkg.b"] == {"pkg.a"}
    assert circles(graph) == [["pkg.a", "pkg.b"]]


@pytest.mark.parametrize("name", sorted(modules()))
def test_module_length(name):
    path = modules()[name]
    text = path.read_text()
    lines = len(text.splitlines())
    if lines > MAX_LINES:
        doc = ast.get_docstring(ast.parse(text)) or ""
        assert LONG_REASON.search(doc), (
            f"{path.relative_to(ROOT)} has {lines} lines: split it, or say in its docstring why "
            f"it stays one module ('over 500 lines because ...')")


def test_top_level_is_a_handful_of_modules_beside_subpackages():
    top = sorted(p.name for p in (ROOT / "eha_hil").glob("*.py") if p.name != "__init__.py")
    assert len(top) <= TOP_LEVEL_MAX, top
    subpackages = {p.parent.name for p in (ROOT / "eha_hil").glob("*/__init__.py")}
    assert {"bus", "timing", "safety", "records", "service", "runs", "control",
            "protocol"} <= subpackages


def test_code_and_docs_say_why_not_when():
    paths = [p for package in PACKAGES for p in (ROOT / package).rglob("*.py")]
    paths += [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}"
            for p in paths for i, line in enumerate(p.read_text().splitlines(), 1)
            if DIARY.search(line)]
    assert hits == []

"""The package's imports form no circle: every import, at module level or inside a function, read from the
source (an import inside a function still ties the two modules together; it only hides the circle)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# pyproject.toml's package-dir: the top-level folders installed as sub-packages of tasknet_edge
FOLDERS = {"tasknet_edge": "tasknet_edge", "tasknet_edge.cli": "cli", "tasknet_edge.export": "export",
           "tasknet_edge.benchmarks": "benchmarks"}


def package_modules() -> dict[str, Path]:
    mods = {}
    for pkg, folder in FOLDERS.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            mods[".".join([pkg, *parts])] = path
    return mods


def imported(module: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """The package modules ``module`` imports: ``from a.b import c`` counts a.b.c when that is a module,
    else a.b; a relative import is resolved against the module's package."""
    out = set()
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in mods:
                name = name.rpartition(".")[0]
            if name and name != module:
                out.add(name)
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each a circle of imports."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while not comp or comp[-1] != v:
                comp.append(stack.pop())
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_cycle_finder_sees_a_circle_through_a_function_level_import():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_reading_imports_counts_imports_inside_functions(tmp_path):
    mods = {"p": tmp_path / "p" / "__init__.py", "p.a": tmp_path / "p" / "a.py", "p.b": tmp_path / "p" / "b.py"}
    for path in mods.values():
        path.parent.mkdir(exist_ok=True)
        path.write_text("")
    mods["p.a"].write_text("def f():\n    from .b import g\n    from p import b\n")
    assert imported("p.a", mods["p.a"], mods) == {"p.b"}


def test_the_package_has_no_import_circles():
    mods = package_modules()
    graph = {m: imported(m, path, mods) for m, path in mods.items()}
    assert sum(len(v) for v in graph.values()) > 200  # the walk reads the imports at all
    circles = cycles(graph)
    assert not circles, "import circles: " + "; ".join(" <-> ".join(c) for c in circles)

"""The package's layout: no import circle between ragno's modules (imports inside functions count too:
a late import hides a circle, it does not break it)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import ragno

SRC = Path(ragno.__file__).resolve().parent


def module_names(root: Path) -> dict[str, Path]:
    """``ragno.a.b`` -> its file, for every module and package of the source tree under ``root``."""
    names = {}
    for p in root.rglob("*.py"):
        parts = ["ragno", *p.relative_to(root).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = p
    return names


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the ragno modules it imports anywhere in its file (a name imported from a package
    counts as that package's module of the same name when there is one)."""
    names = module_names(root)

    def resolve(name: str) -> str | None:
        while name and name not in names:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in names}
    for mod, path in names.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([node.module] if node.module else []))
                targets = [f"{base}.{a.name}" for a in node.names] or [base]
            for t in targets:
                hit = resolve(t)
                if hit and hit != mod and hit != "ragno":
                    graph[mod].add(hit)
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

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
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_detector_finds_a_constructed_circle(tmp_path: Path) -> None:
    (tmp_path / "a.py").write_text("from ragno.b import x\n")
    (tmp_path / "b.py").write_text("def f():\n    from ragno import a  # late\n")
    (tmp_path / "c.py").write_text("import ragno.a\n")
    assert circles(import_graph(tmp_path)) == [["ragno.a", "ragno.b"]]


def test_ragno_has_no_import_circle() -> None:
    graph = import_graph(SRC)
    assert len(graph) > 50 and "ragno.compose.build" in graph
    found = circles(graph)
    assert not found, "import circles: " + "; ".join(" <-> ".join(c) for c in found)


@pytest.mark.parametrize("name", ["ragno.structures", "ragno.errors", "ragno.data.errors", "ragno.compose.plugins",
                                  "ragno.data.grid", "ragno.models.encoders", "ragno.models.mlp"])
def test_the_plugin_contract_imports_from_where_it_says(name: str) -> None:
    import importlib

    assert importlib.import_module(name).__doc__

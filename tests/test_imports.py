"""The package's shape: no import circles, DESIGN's rooms keep to what they may import, and a
module over 600 lines says in its docstring why it is one piece (a paragraph "Why one module").

Every ``.py`` file of protocols/, sim_host/, robots/ and services/ is parsed (ast, not imported)
and every import in it - at module level, inside a function, under ``TYPE_CHECKING`` - becomes an
edge to the most specific module of the tree it names (``from a.b import c`` is ``a.b.c`` when
that is a module, else ``a.b``; relative imports resolved against the file's package). A cycle is
a strongly connected component of that graph with more than one module (or a module importing
itself); the test names one cycle through each.

DESIGN.md's room table, as it stands:

| room | may import (of the tree's rooms) |
|---|---|
| ``protocols/`` | none |
| ``sim_host/`` | protocols |
| ``robots/`` | protocols |
| ``services/`` | protocols (never sim_host or robots internals) |

No exception is documented or needed today: services start sim_host and robots only as
processes (``python -m sim_host``, ``python -m robots.controller`` in manifests), never by import.
"""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import ROOT

ROOMS = ("protocols", "sim_host", "robots", "services")
MAY_IMPORT: dict[str, frozenset[str]] = {
    "protocols": frozenset(),
    "sim_host": frozenset({"protocols"}),
    "robots": frozenset({"protocols"}),
    "services": frozenset({"protocols"}),
}
KNOWN_CYCLES: frozenset[frozenset[str]] = frozenset()
"""Cycles tolerated for now, each with a comment saying why; the test fails once one is gone, so
that its entry goes too. Empty: the last one (experiment <-> remote) went with the split of
experiment.py."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def all_modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for room in ROOMS:
        for path in sorted((ROOT / room).rglob("*.py")):
            if ".venv" not in path.parts:
                out[module_name(path)] = path
    return out


def _base(mod: str, path: Path, node: ast.ImportFrom) -> str:
    """The module a ``from ... import`` names, relative imports resolved."""
    if node.level == 0:
        return node.module or ""
    package = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    if node.level > 1:
        package = package[: len(package) - (node.level - 1)]
    return ".".join([*package, *([node.module] if node.module else [])])


def _inside(name: str, modules: dict[str, Path]) -> str | None:
    """The most specific module of the tree that ``name`` is or lies in, else None."""
    parts = name.split(".")
    while parts:
        candidate = ".".join(parts)
        if candidate in modules:
            return candidate
        parts.pop()
    return None


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for mod, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _base(mod, path, node)
                names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for name in names:
                target = _inside(name, modules)
                if target is not None and target != mod:
                    graph[mod].add(target)
    return graph


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's components, iteratively; only those that hold a cycle."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work: list[tuple[str, list[str]]] = [(root, sorted(graph[root]))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, todo = work[-1]
            if todo:
                w = todo.pop(0)
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, sorted(graph[w])))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp: list[str] = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def a_cycle(graph: dict[str, set[str]], comp: list[str]) -> list[str]:
    """One cycle through the component's first module: a -> b -> ... -> a."""
    members, start = set(comp), comp[0]
    paths: dict[str, list[str]] = {start: [start]}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph[v] & members):
            if w == start:
                return [*paths[v], start]
            if w not in paths:
                paths[w] = [*paths[v], w]
                queue.append(w)
    raise AssertionError(f"no cycle through {start} in {comp}")


def test_the_walker_finds_a_cycle_and_relative_imports() -> None:
    """The walk itself, on the real tree's own shape: a known edge through a relative import
    (robots.controller -> robots.tick_loop) and a function-level one, and a made-up cycle."""
    graph = import_graph(all_modules())
    assert "robots.tick_loop" in graph["robots.controller"]  # ``from .tick_loop import ...``
    assert "protocols.codec" in graph["protocols.messages"]
    assert "robots.agent" in graph["robots.controller"]
    made_up = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    [comp] = strongly_connected(made_up)
    assert comp == ["a", "b", "c"] and a_cycle(made_up, comp) == ["a", "b", "c", "a"]


def test_no_import_circles() -> None:
    graph = import_graph(all_modules())
    cycles = [c for c in strongly_connected(graph) if frozenset(c) not in KNOWN_CYCLES]
    assert not cycles, "import circles: " + "; ".join(" -> ".join(a_cycle(graph, c)) for c in cycles)
    gone = sorted(sorted(c) for c in KNOWN_CYCLES - {frozenset(c) for c in strongly_connected(graph)})
    assert not gone, f"known cycles that no longer exist (remove them from KNOWN_CYCLES): {gone}"


def test_rooms_import_only_what_design_allows() -> None:
    graph = import_graph(all_modules())
    wrong = sorted(
        f"{mod} imports {target}"
        for mod, targets in graph.items()
        for target in targets
        if (room := mod.split(".")[0]) != (other := target.split(".")[0]) and other not in MAY_IMPORT[room]
    )
    assert not wrong, "imports across DESIGN's rooms: " + "; ".join(wrong)


LONG = 600
"""A module over this many lines splits, or says why it is one piece (issue 24)."""
def _says_why(path: Path) -> bool:
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    return any(p.startswith("Why one module") for p in doc.split("\n\n"))


def test_long_modules_split_or_say_why_they_are_one_piece() -> None:
    modules = all_modules()
    long = {m: p for m, p in modules.items() if len(p.read_text().splitlines()) > LONG}
    silent = sorted(m for m, p in long.items() if not _says_why(p))
    assert not silent, f"over {LONG} lines with no 'Why one module' paragraph in the docstring: {silent}"

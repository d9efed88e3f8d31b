"""The package's import graph: no cycles between vg3s modules, counting imports inside functions too."""

from __future__ import annotations

import ast
from pathlib import Path

import vg3s

SRC = Path(vg3s.__file__).resolve().parent


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph() -> dict[str, set[str]]:
    """``module -> the vg3s modules it imports`` (module- and function-level; ``from pkg import name`` counts
    ``pkg.name`` when that is a module, else ``pkg``)."""
    modules = {_module_name(p): p for p in SRC.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for mod, path in modules.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(mod, is_pkg, node)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for t in targets:
                while t and t not in modules:  # vg3s.a.b.name -> the module vg3s.a.b
                    t = t.rpartition(".")[0]
                if t and t != mod:
                    graph[mod].add(t)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _package_parents(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """Drop edges from a package's ``__init__`` to its own submodules (lazy re-exports, not dependencies)."""
    return {m: {t for t in deps if not t.startswith(m + ".")} for m, deps in graph.items()}


def test_there_is_no_import_cycle():
    graph = _package_parents(import_graph())
    assert len(graph) > 50 and graph["vg3s.engine.app"]  # the walk found the package
    assert _cycles(graph) == []


def test_the_walk_finds_a_cycle_when_there_is_one():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_adapters_and_the_kernel_layer_do_not_reach_into_the_decoder():
    """The custom ops live in ``vg3s.ops`` for the adapters (TATR's dropout) and the decoder alike: neither the
    adapters nor the kernel layer import ``vg3s.occupancy``."""
    graph = import_graph()
    leaks = {m: sorted(t for t in deps if t.startswith("vg3s.occupancy")) for m, deps in graph.items()
             if m.startswith(("vg3s.adapters", "vg3s.ops"))}
    assert "vg3s.adapters.tatr" in leaks and "vg3s.ops.dropout" in graph["vg3s.adapters.tatr"]
    assert {m: d for m, d in leaks.items() if d} == {}

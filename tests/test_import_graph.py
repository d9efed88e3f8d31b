"""The package's import graph: no cycles between vg3s modules, and the layer contract of docs/architecture.md,
counting imports inside functions too."""

from __future__ import annotations

import ast
from pathlib import Path

import vg3s

SRC = Path(vg3s.__file__).resolve().parent

#: the layers, bottom first (docs/architecture.md draws the same table). A module may import its own package and
#: the packages of every layer below its own; nothing above, and within its layer only the edges in ALLOWED.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("base", ("vg3s.errors", "vg3s.fileio", "vg3s.suggest")),
    ("host", ("vg3s.system", "vg3s.weights")),
    ("contracts", ("vg3s.contracts", "vg3s.interfaces", "vg3s.registry")),
    ("kernels", ("vg3s.ops",)),
    ("training", ("vg3s.training",)),
    ("components", ("vg3s.data", "vg3s.vfm", "vg3s.adapters", "vg3s.occupancy", "vg3s.viz", "vg3s.testing")),
    ("app", ("vg3s.engine", "vg3s.report")),
    ("top", ("vg3s.api", "vg3s.__main__", "vg3s")),
)

#: the imports allowed between packages of one layer: (importing module or package, imported one) -> why
ALLOWED: dict[tuple[str, str], str] = {
    ("vg3s.interfaces", "vg3s.contracts"): "the public names of the contract modules, re-exported",
    ("vg3s.occupancy", "vg3s.data.labels"): "the lifter, the loss and the metrics read the dataset's label set",
    ("vg3s.occupancy.rayiou", "vg3s.data.rays"): "RayIoU marches the LiDAR rays the datasets cast",
    ("vg3s.viz", "vg3s.data"): "the exports read the label colours and the camera layout",
    ("vg3s.testing", "vg3s.data"): "check_dataset builds and collates the dataset it checks",
    ("vg3s.vfm.pretrain", "vg3s.data"): "pretraining renders its views from the synthetic world",
    ("vg3s.engine", "vg3s.report.render"): "evaluation prints its metrics with the report's Markdown table formatter",
}

# --- known exceptions: imports that break the contract and are being moved; delete each entry with its import
KNOWN: dict[tuple[str, str], str] = {}
# --- end of the known exceptions


def _module_name(path: Path, root: Path = SRC) -> str:
    rel = path.relative_to(root.parent).with_suffix("")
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


def import_edges(root: Path = SRC) -> dict[str, dict[str, int]]:
    """``module -> {imported vg3s module: the line of its first import}`` (module- and function-level;
    ``from pkg import name`` counts ``pkg.name`` when that is a module, else ``pkg``)."""
    modules = {_module_name(p, root): p for p in root.rglob("*.py")}
    edges: dict[str, dict[str, int]] = {m: {} for m in modules}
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
                    edges[mod][t] = min(edges[mod].get(t, node.lineno), node.lineno)
    return edges


def import_graph() -> dict[str, set[str]]:
    """``module -> the vg3s modules it imports`` (see :func:`import_edges`)."""
    return {m: set(deps) for m, deps in import_edges().items()}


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


def _within(module: str, prefix: str) -> bool:
    """Whether ``prefix`` names ``module`` or a package above it (``vg3s`` itself: only the root ``__init__``)."""
    return module == prefix or (prefix != "vg3s" and module.startswith(prefix + "."))


def _layer_of(module: str) -> tuple[int, str] | None:
    """``(layer index, package)`` of the longest package in :data:`LAYERS` that holds ``module``."""
    hits = [(len(p), i, p) for i, (_, packages) in enumerate(LAYERS) for p in packages if _within(module, p)]
    return max(hits)[1:] if hits else None


def _listed(table: dict[tuple[str, str], str], module: str, target: str) -> str | None:
    return next((why for (a, b), why in table.items() if _within(module, a) and _within(target, b)), None)


def layer_violations(edges: dict[str, dict[str, int]], root: Path = SRC,
                     known: dict[tuple[str, str], str] = KNOWN) -> list[str]:
    """One ``"path:line: module imports target: rule"`` line per import that breaks the layer contract."""
    out = []
    for module in sorted(edges):
        path = (root.parent / module.replace(".", "/")).with_suffix(".py")
        path = path if path.is_file() else path.with_suffix("") / "__init__.py"
        where = path.relative_to(root.parent)
        here = _layer_of(module)
        if here is None:
            out.append(f"{where}:1: {module} is in no layer: add its package to LAYERS (and docs/architecture.md)")
            continue
        for target, line in sorted(edges[module].items(), key=lambda e: e[1]):
            there = _layer_of(target)
            if there is None or there[1] == here[1] or there[0] < here[0] or _listed(known, module, target):
                continue  # an unlisted target is reported as its own module
            (i, pkg), (j, tpkg) = here, there
            if j > i:
                rule = (f"the {LAYERS[i][0]} layer ({pkg}) may not import the {LAYERS[j][0]} layer above it "
                        f"({tpkg})")
            elif _listed(ALLOWED, module, target):
                continue
            else:
                rule = (f"{pkg} and {tpkg} are both in the {LAYERS[i][0]} layer and ALLOWED lists no such import")
            out.append(f"{where}:{line}: {module} imports {target}: {rule}")
    return out


def test_every_import_follows_the_layer_contract():
    edges = import_edges()
    assert "vg3s.registry.hydra" in edges and "vg3s.errors" in edges["vg3s.registry.hydra"]
    problems = layer_violations(edges)
    assert not problems, "imports against the layer contract (docs/architecture.md):\n" + "\n".join(problems)


def test_the_layer_table_names_packages_that_exist():
    listed = [p for _, packages in LAYERS for p in packages]
    assert len(listed) == len(set(listed))
    edges = import_edges()
    assert all(any(_within(m, p) for m in edges) for p in listed)
    assert all(any(_within(m, a) for m in edges) and any(_within(m, b) for m in edges) for a, b in ALLOWED)


def test_the_layer_check_fails_on_a_fabricated_violation(tmp_path):
    """A bottom-layer module importing the engine inside a function, a component importing another one, and a
    package in no layer are each reported with their file, line and rule."""
    pkg = tmp_path / "vg3s"
    for name, text in {"__init__.py": "", "errors.py": "def f():\n    import os\n    from vg3s.engine import run\n",
                       "engine/__init__.py": "from vg3s.errors import f\nrun = f\n",
                       "adapters/__init__.py": "from vg3s.occupancy import x\n", "occupancy/__init__.py": "x = 1\n",
                       "occupancy/loss.py": "from vg3s.data import labels\n", "data/__init__.py": "",
                       "data/labels.py": "", "extra.py": ""}.items():
        (pkg / name).parent.mkdir(parents=True, exist_ok=True)
        (pkg / name).write_text(text)
    problems = layer_violations(import_edges(pkg), pkg, known={})
    assert problems == [
        "vg3s/adapters/__init__.py:1: vg3s.adapters imports vg3s.occupancy: vg3s.adapters and vg3s.occupancy are "
        "both in the components layer and ALLOWED lists no such import",
        "vg3s/errors.py:3: vg3s.errors imports vg3s.engine: the base layer (vg3s.errors) may not import the app "
        "layer above it (vg3s.engine)",
        "vg3s/extra.py:1: vg3s.extra is in no layer: add its package to LAYERS (and docs/architecture.md)",
    ]

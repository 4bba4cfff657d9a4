#!/usr/bin/env python3
"""The import graph of ``src/ndmpc``: its circles and its imports that point up.

    python scripts/import_graph.py [--layers FILE] [--edges]

Every ``import`` and ``from ... import`` of every module, at module level or inside a function,
is an edge to the ndmpc module it names (a name taken from a package is resolved to its
submodule when there is one). A *circle* is a set of modules that import each other in a loop
(a strongly connected component of more than one module). An *upward* import is one from a
module to a module of a higher layer; layers are listed lowest first, one a line, each a few
module prefixes (``ndmpc.model ndmpc.config``); a module belongs to the layer of its longest
matching prefix. Without ``--layers`` the layers are :data:`LAYERS`, the layout of
``docs/DESIGN.md``. Exits 1 when there is a circle or an upward import.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"

# lowest first: a module may import modules of its own layer (no circle) and of lower ones
LAYERS = [
    "ndmpc.errors ndmpc.env ndmpc.provenance ndmpc.defaults ndmpc.geometry",
    "ndmpc.config",
    "ndmpc.model ndmpc.scenarios",
    "ndmpc.formation",
    "ndmpc.control",
    "ndmpc.plant ndmpc.bus ndmpc.output",
    "ndmpc.flight",
    "ndmpc.suite",
    "ndmpc.api ndmpc",
    "ndmpc.cli ndmpc.__main__",
]


def module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted((SRC / "ndmpc").rglob("*.py"))}


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The ndmpc modules that module ``name`` imports."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:  # "import ndmpc.model.kinematics as k" -> the module itself
                t = t.rsplit(".", 1)[0] if "." in t else ""
            if t and t != name:
                out.add(t)
    return out


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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


def layer_of(name: str, layers: list[list[str]]) -> int:
    best, depth = -1, -1
    for n, prefixes in enumerate(layers):
        for p in prefixes:
            if (name == p or name.startswith(p + ".")) and len(p) > depth:
                best, depth = n, len(p)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layers", type=Path, help="a file of layers, lowest first (default: LAYERS in this script)")
    ap.add_argument("--edges", action="store_true", help="also print every edge")
    args = ap.parse_args(argv)
    lines = args.layers.read_text().splitlines() if args.layers else LAYERS
    layers = [line.split() for line in lines if line.strip() and not line.startswith("#")]
    mods = modules()
    graph = {m: imports(m, p, set(mods)) for m, p in mods.items()}
    found = circles(graph)
    unplaced = sorted(m for m in mods if layer_of(m, layers) < 0)
    upward = sorted(
        (a, b)
        for a, targets in graph.items()
        for b in targets
        if layer_of(a, layers) >= 0 and layer_of(b, layers) > layer_of(a, layers)
    )
    print(f"{len(mods)} modules, {sum(len(t) for t in graph.values())} imports")
    if args.edges:
        for a in sorted(graph):
            for b in sorted(graph[a]):
                print(f"  {a} -> {b}")
    print(f"circles: {len(found)}")
    for c in found:
        print("  " + " <-> ".join(c))
    print(f"upward imports: {len(upward)}")
    for a, b in upward:
        print(f"  {a} (layer {layer_of(a, layers)}) -> {b} (layer {layer_of(b, layers)})")
    if unplaced:
        print(f"modules in no layer: {', '.join(unplaced)}")
    return 1 if found or upward or unplaced else 0


if __name__ == "__main__":
    sys.exit(main())

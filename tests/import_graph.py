"""The import graph of ``explorevla_rl`` read from the source with `ast`: by package, circles between files,
and imports that run from a lower layer to a higher one (the layer order of docs/design.md).

Every ``import`` and ``from ... import`` counts, wherever it is written (top of the file, inside a function,
under ``if TYPE_CHECKING:``): a lazy or type-only import is still a dependency. ``from pkg import name``
is an edge to ``pkg/name.py`` when that file exists, else to ``pkg/__init__.py``. Imports by string
(``importlib.import_module``, the CLI's command table) are not seen.

Usage:
    python tests/import_graph.py            # the package graph, the circles and the layer violations
    python tests/import_graph.py --edges    # also every file-level edge between packages
"""

from __future__ import annotations

import argparse
import ast
from collections import defaultdict
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parents[1] / "explorevla_rl"

#: the layers of docs/design.md, lowest first: a module may import its own layer or a lower one
LAYERS = (
    "foundation",  # explorevla_rl/__init__.py and the top-level modules: schema.py, defaults.py, ...
    "scenes",
    "scoring",
    "planning",
    "sim",
    "convert",
    "policies",
    "world_model",
    "rewards",
    "envs",
    "distributed",
    "losses",
    "eval",
    "training",
    "commands",  # cli.py and every */commands.py, *_cli.py, scenes/synthetic/cli.py
)
FOUNDATION = ("explorevla_rl",)


def module_files(root: Path = PACKAGE_ROOT) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file of the package."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def file_edges(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the package modules it imports (itself excluded)."""
    top = next(iter(modules)).split(".")[0]
    edges: dict[str, set[str]] = defaultdict(set)
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: from the package of this module
                    base = name.split(".") if is_package else name.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    source = ".".join([*base, *([node.module] if node.module else [])])
                else:
                    source = node.module or ""
                targets = [
                    f"{source}.{a.name}" if f"{source}.{a.name}" in modules else source for a in node.names
                ]
            for target in targets:
                if target != top and not target.startswith(top + "."):
                    continue
                while target and target not in modules:  # a name inside a module: the module
                    target = target.rpartition(".")[0]
                if target and target != name:
                    edges[name].add(target)
    return edges


def layer_of(module: str) -> str:
    """The layer (`LAYERS`) a module belongs to."""
    parts = module.split(".")
    last = parts[-1]
    if module == "explorevla_rl.cli" or last == "commands" or last.endswith("_cli") or (
        len(parts) > 2 and last == "cli"
    ):
        return "commands"
    if module in FOUNDATION or (len(parts) == 2 and parts[1] not in LAYERS):
        return "foundation"  # the package itself and its top-level modules (schema, defaults, ...)
    return parts[1]


def circles(edges: dict[str, set[str]], ignore: set[tuple[str, str]] = frozenset()) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), sorted; edges in ``ignore``
    are left out."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0

    def visit(v: str) -> None:
        nonlocal counter
        index[v] = low[v] = counter
        counter += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if (v, w) in ignore:
                continue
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

    for v in sorted(set(edges) | {w for ws in edges.values() for w in ws}):
        if v not in index:
            visit(v)
    return sorted(found)


def upward_edges(edges: dict[str, set[str]]) -> list[tuple[str, str]]:
    """``(importer, imported)`` pairs where the imported module sits in a higher layer."""
    rank = {layer: i for i, layer in enumerate(LAYERS)}
    return sorted(
        (a, b) for a, bs in edges.items() for b in bs if rank[layer_of(b)] > rank[layer_of(a)]
    )


def package_graph(edges: dict[str, set[str]]) -> dict[str, set[str]]:
    """Package -> the packages it imports (by layer name; ``foundation`` for the root modules)."""
    out: dict[str, set[str]] = defaultdict(set)
    for a, bs in edges.items():
        for b in bs:
            if layer_of(a) != layer_of(b):
                out[layer_of(a)].add(layer_of(b))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--edges", action="store_true", help="also print the file-level edges between layers")
    args = parser.parse_args()
    edges = file_edges(module_files())
    graph = package_graph(edges)
    print("layers, lowest first, and what each imports:")
    for layer in LAYERS:
        print(f"  {layer:12s} -> {', '.join(sorted(graph.get(layer, ()), key=LAYERS.index)) or '-'}")
    print("import circles between files:")
    for component in circles(edges) or [["none"]]:
        print("  " + " <-> ".join(component))
    print("imports from a lower layer to a higher one:")
    for a, b in upward_edges(edges) or [("none", "")]:
        print(f"  {a} -> {b}" if b else "  none")
    if args.edges:
        print("file-level edges between layers:")
        for a in sorted(edges):
            for b in sorted(edges[a]):
                if layer_of(a) != layer_of(b):
                    print(f"  {a} -> {b}")


if __name__ == "__main__":
    main()

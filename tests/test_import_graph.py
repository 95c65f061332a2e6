"""No import circle between files, and no import from a lower layer to a higher one (docs/design.md)."""

from __future__ import annotations

import import_graph
import pytest

# Imports that break a rule, each with the move that will remove it; none is left. An entry that no longer
# occurs fails the test: delete it with its fix.
ALLOWED_UPWARD: set[tuple[str, str]] = set()
ALLOWED_CIRCLE_EDGES: set[tuple[str, str]] = set()  # none left (an edge to ignore, with its move)


@pytest.fixture(scope="module")
def edges():
    return import_graph.file_edges(import_graph.module_files())


def test_no_import_circle_between_files(edges):
    found = import_graph.circles(edges, ignore=ALLOWED_CIRCLE_EDGES)
    assert not found, "import circles between files:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_no_import_from_a_lower_layer_to_a_higher_one(edges):
    upward = set(import_graph.upward_edges(edges))
    assert not upward - ALLOWED_UPWARD, "upward imports (docs/design.md, layers):\n" + "\n".join(
        f"{a} ({import_graph.layer_of(a)}) -> {b} ({import_graph.layer_of(b)})"
        for a, b in sorted(upward - ALLOWED_UPWARD)
    )
    gone = ALLOWED_UPWARD - upward
    assert not gone, f"allowed but gone (delete from ALLOWED_UPWARD): {gone}"


def test_every_allowed_circle_edge_still_exists(edges):
    gone = {(a, b) for a, b in ALLOWED_CIRCLE_EDGES if b not in edges.get(a, ())}
    assert not gone, f"allowed but gone (delete from ALLOWED_CIRCLE_EDGES): {gone}"


def test_every_package_has_a_layer():
    packages = {p.name for p in import_graph.PACKAGE_ROOT.iterdir() if (p / "__init__.py").is_file()}
    assert packages <= set(import_graph.LAYERS)


def _package(root, files: dict[str, str]):
    for rel, text in files.items():
        path = root / "explorevla_rl" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return import_graph.file_edges(import_graph.module_files(root / "explorevla_rl"))


def test_the_graph_finds_type_only_and_lazy_circles(tmp_path):
    edges = _package(tmp_path, {
        "__init__.py": "",
        "scoring/__init__.py": "",
        "scoring/a.py": (
            "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from explorevla_rl.scoring.b import B\n"
        ),
        "scoring/b.py": "def f():\n    from .a import x\n",
        "scoring/c.py": "from explorevla_rl.scoring import a\n",
    })
    assert edges["explorevla_rl.scoring.c"] == {"explorevla_rl.scoring.a"}
    assert import_graph.circles(edges) == [["explorevla_rl.scoring.a", "explorevla_rl.scoring.b"]]
    ignore = {("explorevla_rl.scoring.a", "explorevla_rl.scoring.b")}
    assert import_graph.circles(edges, ignore=ignore) == []


def test_the_graph_finds_an_upward_import_and_places_commands_on_top(tmp_path):
    edges = _package(tmp_path, {
        "__init__.py": "",
        "schema.py": "",
        "scenes/__init__.py": "",
        "scenes/scene.py": "from explorevla_rl import schema\nfrom explorevla_rl.scoring import geometry\n",
        "scenes/commands.py": "from explorevla_rl.training import grpo\n",
        "scoring/__init__.py": "",
        "scoring/geometry.py": "OBB = 1\n",
        "training/__init__.py": "",
        "training/grpo.py": "",
    })
    upward = [("explorevla_rl.scenes.scene", "explorevla_rl.scoring.geometry")]  # not commands -> training
    assert import_graph.upward_edges(edges) == upward
    assert import_graph.layer_of("explorevla_rl.scenes.commands") == "commands"
    assert import_graph.layer_of("explorevla_rl.schema") == "foundation"

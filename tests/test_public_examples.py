"""Every public class of the package shows a runnable example in its docstring (pytest runs them)."""

from __future__ import annotations

import ast
from pathlib import Path

import explorevla_rl

PACKAGE = Path(explorevla_rl.__file__).parent


def _public_classes_without_example(root: Path) -> list[str]:
    """``file:line name`` of every module-level public class whose docstring has no ``>>>`` line."""
    missing = []
    for path in sorted(root.rglob("*.py")):
        if any(part.startswith("_") and part != "__init__.py" for part in path.relative_to(root).parts):
            continue
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            public = isinstance(node, ast.ClassDef) and not node.name.startswith("_")
            if public and ">>>" not in (ast.get_docstring(node) or ""):
                missing.append(f"{path.relative_to(root.parent)}:{node.lineno} {node.name}")
    return missing


def test_every_public_class_has_an_example():
    missing = _public_classes_without_example(PACKAGE)
    assert not missing, "public classes without an 'Example:' doctest:\n" + "\n".join(missing)


def test_the_check_finds_a_class_without_an_example(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "mod.py").write_text(
        'class Shown:\n    """Doc.\n\n    >>> 1 + 1\n    2\n    """\n\n\n'
        'class Bare:\n    """No example."""\n\n\nclass _Private:\n    pass\n'
    )
    assert _public_classes_without_example(pkg) == ["pkg/mod.py:9 Bare"]

"""`lazy_exports`: a package's public names imported on first use (PEP 562), so that importing one of its
light submodules (a command module, a schema) does not import the heavy ones (torch, TorchRL).

Example:
    >>> import sys, types
    >>> from explorevla_rl.lazy import lazy_exports
    >>> pkg = types.ModuleType("pkg")
    >>> sys.modules["pkg"] = pkg
    >>> pkg.__getattr__, pkg.__dir__ = lazy_exports("pkg", {"sqrt": "math"})
    >>> pkg.sqrt(9.0), "sqrt" in dir(pkg)
    (3.0, True)
    >>> pkg.cbrt
    Traceback (most recent call last):
    ...
    AttributeError: module 'pkg' has no attribute 'cbrt'
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(
    package: str, exports: Mapping[str, str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for ``package``: ``exports`` maps each public name to the module that
    defines it; a name is imported on first access and then kept in the package's namespace."""

    def get_attribute(name: str) -> Any:
        if name in exports:
            value = getattr(importlib.import_module(exports[name]), name)
            setattr(sys.modules[package], name, value)
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def list_names() -> list[str]:
        return sorted(set(vars(sys.modules[package])) | set(exports))

    return get_attribute, list_names

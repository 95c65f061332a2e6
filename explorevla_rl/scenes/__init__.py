"""Logs -> typed scenes: the `Scene` tensorclass, MCAP scene logs, datasets with a memmap cache.

The names below load on first use, so ``import explorevla_rl.scenes.scene`` stays light.

Example:
    >>> from explorevla_rl.scenes import Scene, SceneFormatError, write_log
    >>> issubclass(SceneFormatError, ValueError)
    True
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "Scene": "explorevla_rl.scenes.scene",
    "stack_scenes": "explorevla_rl.scenes.scene",
    "SceneFormatError": "explorevla_rl.scenes.errors",
    "write_log": "explorevla_rl.scenes.mcap_io",
    "read_log": "explorevla_rl.scenes.mcap_io",
    "LogReader": "explorevla_rl.scenes.mcap_io",
    "write_dataset": "explorevla_rl.scenes.dataset",
    "DatasetWriter": "explorevla_rl.scenes.dataset",
    "SceneDataset": "explorevla_rl.scenes.dataset",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))

"""Logs -> typed scenes: the `Scene` tensorclass, MCAP scene logs, datasets with a memmap cache.

The names below load on first use, so ``import explorevla_rl.scenes.scene`` stays light.

Example:
    >>> from explorevla_rl.scenes import Scene, SceneFormatError, write_log
    >>> issubclass(SceneFormatError, ValueError)
    True
"""

from __future__ import annotations

from explorevla_rl.lazy import lazy_exports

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
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

"""World model: LFQ image tokenizer, unified planning + generation transformer, token-entropy bonus.

Modules: `config` (validated dataclasses), `tokenizer` (conv encoder/decoder + vector-quantize-pytorch
LFQ), `attention` (omni-attention mask), `layers`, `model` (`UnifiedModel`), `functional` (pure maths),
`entropy` (`token_entropy`), `normalizer` (`EntropyNormalizer`), `checkpoint`, `stage1` (`train_stage1`),
`perturbations`, `analysis` (Table 3), `commands` (CLI). Names below load on first use.

Example:
    >>> from explorevla_rl.world_model import EntropyNormalizer, ModelConfig
    >>> ModelConfig().dim
    128
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "ModelConfig": "explorevla_rl.world_model.config",
    "TokenizerConfig": "explorevla_rl.world_model.config",
    "Stage1Config": "explorevla_rl.world_model.config",
    "ImageTokenizer": "explorevla_rl.world_model.tokenizer",
    "UnifiedModel": "explorevla_rl.world_model.model",
    "token_entropy": "explorevla_rl.world_model.entropy",
    "EntropyNormalizer": "explorevla_rl.world_model.normalizer",
    "save_checkpoint": "explorevla_rl.world_model.checkpoint",
    "load_checkpoint": "explorevla_rl.world_model.checkpoint",
    "train_stage1": "explorevla_rl.world_model.stage1",
    "analyze_bonus": "explorevla_rl.world_model.analysis",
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

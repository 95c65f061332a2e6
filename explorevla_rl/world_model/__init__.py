"""World model: LFQ image tokenizer, unified planning + generation transformer, token-entropy bonus.

Modules: `config` (validated dataclasses), `tokenizer` (conv encoder/decoder + vector-quantize-pytorch
LFQ), `attention` (omni-attention mask), `layers`, `model` (`UnifiedModel`), `prefix` (the per-scene
prefix both backbones reuse), `functional` (pure maths), `entropy` (`token_entropy`), `normalizer`
(`EntropyNormalizer`), `agent_perception` (`AgentPerception`: the agents ahead, seen in the frames),
`checkpoint`, `perturbations`, `analysis` (Table 3), `evaluation` (what the world
model sees), `commands` (CLI). Training it (stage 1, the tokenizer) lives in `explorevla_rl.training`
(`train_stage1`). Names below load on first use.

Example:
    >>> from explorevla_rl.world_model import EntropyNormalizer, ModelConfig
    >>> ModelConfig().dim
    128
"""

from __future__ import annotations

from explorevla_rl.lazy import lazy_exports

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
    "analyze_bonus": "explorevla_rl.world_model.analysis",
    "AgentPerception": "explorevla_rl.world_model.agent_perception",
    "AgentPerceptionConfig": "explorevla_rl.world_model.agent_perception",
    "save_agent_perception": "explorevla_rl.world_model.checkpoint",
    "load_agent_perception": "explorevla_rl.world_model.checkpoint",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

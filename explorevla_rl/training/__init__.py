"""Training: stage 1 (`train_stage1`: the tokenizer, world-model pre-training and supervised fine-tuning)
and stage 2 (the GRPO config, the loop, its builders and atomic checkpoints).

Example:
    >>> from explorevla_rl.training import GRPOConfig, train_grpo
    >>> GRPOConfig().group_size
    8
"""

from __future__ import annotations

from explorevla_rl.lazy import lazy_exports

# loaded on first use, so that importing `config` or the CLI's `commands` stays light (no torch)
_EXPORTS = {
    "load_training_state": "explorevla_rl.training.checkpoint",
    "read_training_state": "explorevla_rl.training.checkpoint",
    "save_training_state": "explorevla_rl.training.checkpoint",
    "GRPOConfig": "explorevla_rl.training.config",
    "paper": "explorevla_rl.training.config",
    "small_cpu": "explorevla_rl.training.config",
    "train_grpo": "explorevla_rl.training.grpo",
    "ProbeSet": "explorevla_rl.training.probe",
    "train_stage1": "explorevla_rl.training.stage1",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

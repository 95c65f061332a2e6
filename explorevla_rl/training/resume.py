"""Whether a run may resume a checkpoint: the settings that must match, checked in one place.

Both loops (`explorevla_rl.training.grpo`, `explorevla_rl.training.closed_loop_grpo`) store
`stored_config` in their checkpoints and call `check_resumable` before they load one.

Example:
    >>> from explorevla_rl.training.config import small_cpu
    >>> saved = stored_config(small_cpu(seed=0))
    >>> check_resumable(small_cpu(seed=0, steps=90), saved, "last.pt")  # more steps: resumable
    >>> check_resumable(small_cpu(seed=1), saved, "last.pt")
    Traceback (most recent call last):
    ...
    ValueError: cannot resume last.pt: it was written with seed=0, this run has seed=1; resume with the ...
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from explorevla_rl.training.config import GRPOConfig

__all__ = ["RESUME_FIELDS", "check_resumable", "stored_config"]

#: fields that must be equal for a checkpoint to be resumed by a config (the others, e.g. ``steps``,
#: ``eval_every`` or the logger, may change between the run and its resume)
RESUME_FIELDS = (
    "scenes", "stage1_checkpoint", "train_split", "env", "group_size", "batch_size", "minibatch_size",
    "epochs", "seed", "lora_rank", "lora_alpha", "lora_target_modules", "train_head", "reward",
    "reward_terms", "pdm_version", "safety_delta", "bonus_weight", "kl_coef", "kl_estimator",
    "advantage_scale", "learning_rate", "lr_schedule", "weight_decay", "max_grad_norm", "clip_epsilon",
    "clip_epsilon_high", "min_log_std", "noise", "noise_settings", "hold_coef", "bc_coef", "policy",
    "residual_reads_plan", "perception_checkpoint",
)


def stored_config(config: GRPOConfig) -> dict[str, Any]:
    """The config as checkpoints and summaries store it: its dict, data and model paths absolute."""
    values = config.to_dict()
    for name in ("scenes", "stage1_checkpoint", "perception_checkpoint"):
        if values[name] is not None:
            values[name] = str(Path(values[name]).resolve())
    return values


def check_resumable(config: GRPOConfig, saved: dict[str, Any], path: str | os.PathLike) -> None:
    """Refuse to resume the checkpoint at ``path`` (whose stored config is ``saved``) with ``config`` when
    a `RESUME_FIELDS` setting differs, naming it. A field added after the checkpoint was written counts
    as its default there."""
    mine = stored_config(config)
    newer = GRPOConfig().to_dict()
    for name in RESUME_FIELDS:
        theirs = saved.get(name, newer[name])
        if mine.get(name) != theirs:
            raise ValueError(f"cannot resume {path}: it was written with {name}={theirs!r}, this run has "
                             f"{name}={mine.get(name)!r}; resume with the same settings or choose a new "
                             "out_dir")

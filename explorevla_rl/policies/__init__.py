"""The trajectory policy (TorchRL ``ProbabilisticActor``) and its LoRA adapters (peft)."""

from explorevla_rl.policies.actor import TrajectoryGaussian, make_trajectory_actor
from explorevla_rl.policies.lora import (
    adapters_disabled,
    apply_lora,
    has_adapters,
    load_adapters,
    merge_adapters,
    save_adapters,
    trainable_parameters,
)

__all__ = [
    "TrajectoryGaussian",
    "adapters_disabled",
    "apply_lora",
    "has_adapters",
    "load_adapters",
    "make_trajectory_actor",
    "merge_adapters",
    "save_adapters",
    "trainable_parameters",
]

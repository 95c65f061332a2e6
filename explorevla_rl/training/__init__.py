"""Stage-2 training: the GRPO config, the loop, its builders and atomic checkpoints.

Example:
    >>> from explorevla_rl.training import GRPOConfig, train_grpo
    >>> GRPOConfig().group_size
    8
"""

from explorevla_rl.training.checkpoint import load_training_state, read_training_state, save_training_state
from explorevla_rl.training.config import GRPOConfig, paper, small_cpu
from explorevla_rl.training.grpo import train_grpo

__all__ = ["GRPOConfig", "load_training_state", "paper", "read_training_state", "save_training_state",
           "small_cpu", "train_grpo"]

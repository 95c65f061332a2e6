"""The continuous GRPO loss (a TorchRL ``LossModule``), group-relative advantages, and their pure maths."""

from explorevla_rl.losses import functional
from explorevla_rl.losses.advantage import GroupRelativeAdvantage
from explorevla_rl.losses.grpo import GRPOLoss

__all__ = ["GRPOLoss", "GroupRelativeAdvantage", "functional"]

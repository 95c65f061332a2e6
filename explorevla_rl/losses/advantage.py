"""Group-relative advantages for GRPO as a TensorDict module (the maths: `functional.group_advantages`)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from explorevla_rl import schema
from explorevla_rl.losses import functional as F

__all__ = ["ZERO_VARIANCE_KEY", "GroupRelativeAdvantage"]

#: bool [N]: the row's group had all-equal rewards (its advantage is exactly 0)
ZERO_VARIANCE_KEY = "zero_variance_group"


class GroupRelativeAdvantage(TensorDictModuleBase):
    """Writes ``A = (R - mean of group) / s`` for the rows of a batch, groups given by ``group_id``.

    ``scale="group"`` divides by the group's std + ``eps`` (GRPO), ``"batch"`` by the batch's reward std +
    ``eps``, ``"none"`` by nothing (Dr. GRPO). Groups whose rewards are all equal get advantage 0 and are
    flagged per row under ``zero_variance_key``; `count_zero_variance_groups` counts them. Any batch
    shape works (rows are flattened). The advantage has the reward's shape: ``[*R, 1]`` for the env's
    ``("next", "reward")``, as TorchRL's value estimators write it, so that TorchRL losses such as
    ``ClipPPOLoss`` read it as they read GAE's (`GRPOLoss` accepts ``[*R]`` and ``[*R, 1]``).

    Shapes:
        td [*R] with reward [*R, 1] (or [*R]) and group_id int64 [*R] -> writes advantage [*R, 1] (or [*R];
        float32) and zero_variance_group bool [*R]

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("next", "reward"): torch.tensor([[1.0], [3.0], [2.0], [2.0]]),
        ...                  "group_id": torch.tensor([7, 7, 9, 9])}, batch_size=[4])
        >>> module = GroupRelativeAdvantage(scale="group")
        >>> td = module(td)
        >>> td["advantage"].squeeze(-1), td["advantage"].shape
        (tensor([-0.7071,  0.7071,  0.0000,  0.0000]), torch.Size([4, 1]))
        >>> module.count_zero_variance_groups(td)
        1
    """

    def __init__(self, *, scale: F.AdvantageScale = "group", eps: float = 1e-6,
                 reward_key: NestedKey = schema.REWARD_KEY, group_key: NestedKey = schema.GROUP_ID_KEY,
                 advantage_key: NestedKey = schema.ADVANTAGE_KEY,
                 zero_variance_key: NestedKey = ZERO_VARIANCE_KEY) -> None:
        super().__init__()
        if scale not in F.ADVANTAGE_SCALES:
            raise ValueError(f"scale must be one of {F.ADVANTAGE_SCALES}, got {scale!r}")
        if eps < 0:
            raise ValueError(f"eps must be >= 0, got {eps}")
        self.scale = scale
        self.eps = float(eps)
        self.reward_key, self.group_key = reward_key, group_key
        self.advantage_key, self.zero_variance_key = advantage_key, zero_variance_key
        self.in_keys = [reward_key, group_key]
        self.out_keys = [advantage_key, zero_variance_key]

    def compute(self, rewards: torch.Tensor, group_ids: torch.Tensor) -> F.GroupAdvantages:
        """Advantages of flat rows. Shapes: rewards [N] or [N, 1], group_ids [N] -> `F.GroupAdvantages`."""
        return F.group_advantages(rewards, group_ids, scale=self.scale, eps=self.eps)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            if key not in tensordict.keys(include_nested=True):
                raise KeyError(f"GroupRelativeAdvantage needs {key!r} in the input; it has "
                               f"{sorted(map(str, tensordict.keys(include_nested=True, leaves_only=True)))}")
        group_ids = tensordict.get(self.group_key)
        rewards = tensordict.get(self.reward_key)
        rows = group_ids.shape  # [*R]
        if rewards.shape not in (rows, (*rows, 1)):
            raise ValueError(f"{self.reward_key!r} has shape {tuple(rewards.shape)}, expected "
                             f"{(*tuple(rows), 1)} or {tuple(rows)} to match {self.group_key!r}")
        result = self.compute(rewards.reshape(-1), group_ids.reshape(-1))  # flat [N]
        # the reward's shape: [*R, 1] (TorchRL's convention for per-step values) or [*R]
        tensordict.set(self.advantage_key, result.advantage.reshape(rewards.shape).float())
        tensordict.set(self.zero_variance_key, result.zero_variance.reshape(rows))
        return tensordict

    def count_zero_variance_groups(self, tensordict: TensorDictBase) -> int:
        """Number of distinct groups flagged by the last `forward` on ``tensordict``."""
        flagged = tensordict.get(self.group_key)[tensordict.get(self.zero_variance_key)]
        return int(torch.unique(flagged).numel())

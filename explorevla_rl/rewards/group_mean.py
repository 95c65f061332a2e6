"""`GroupMean`: a term's value replaced by its mean over each group, the control of a bonus's content.

GRPO compares the G candidates of one scene with each other, so what a bonus teaches is how it differs
between them. Behind the safety gate it also has a level: the gate adds ``weight * b`` to every candidate
above the threshold, so a bonus that were the same for all of a scene's candidates would still pay for
crossing it. `GroupMean` keeps that level and removes the differences: each row gets its group's mean
(the rows of one group are adjacent, ``"group_id"``). Training with ``GroupMean(bonus)`` in place of the
bonus (`benchmarks/grpo_heldout.py --bonus-group-mean`) measures what the differences themselves add.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from explorevla_rl.rewards.group_mean import GroupMean
    >>> bonus = lambda td, scenes: td["b"]
    >>> bonus.name = "bonus"
    >>> td = TensorDict(b=torch.tensor([0.2, 0.4, 1.0, 0.0]), group_id=torch.tensor([5, 5, 6, 6]),
    ...                 batch_size=[4])
    >>> GroupMean(bonus)(td, None)
    tensor([0.3000, 0.3000, 0.5000, 0.5000])
"""

from __future__ import annotations

from tensordict import TensorDict, TensorDictBase

from explorevla_rl.rewards.base import (
    RewardTerm,
    evaluate_term,
    group_size_of,
    term_name,
    term_outputs,
    term_parts,
)
from explorevla_rl.scenes.scene import Scene

__all__ = ["GroupMean"]


class GroupMean(RewardTerm):
    """``term``'s value with each row replaced by its group's mean; its other entries passed through.

    The name, the extra entries and the quality or bonus part are ``term``'s, so the wrapped term stands
    wherever ``term`` stood (e.g. as the ``bonus`` of a `SafetyGatedReward`).

    Shapes:
        td [N] (rows laid out [B, G], ``"group_id"``), scenes [N] -> entries [N]

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from explorevla_rl.rewards import SafetyGatedReward
        >>> q = lambda td, scenes: td["q"]
        >>> q.name = "pdms"
        >>> b = lambda td, scenes: td["b"]
        >>> b.name = "bonus"
        >>> td = TensorDict(q=torch.tensor([0.95, 0.5]), b=torch.tensor([0.0, 0.4]),
        ...                 group_id=torch.tensor([3, 3]), batch_size=[2])
        >>> gated = SafetyGatedReward(quality=q, bonus=GroupMean(b), delta=0.9, weight=0.5)
        >>> gated(td, None)  # the first row: 0.95 + 0.5 * (0.0 + 0.4) / 2
        tensor([1.0500, 0.5000])
    """

    def __init__(self, term: object) -> None:
        self.term = term
        self.name = term_name(term)
        outputs = term_outputs(term)
        self.extra_outputs = {k: v for k, v in outputs.items() if k != self.name}
        self.quality_entry, self.bonus_entry = term_parts(term)

    def evaluate(self, td: TensorDictBase, scenes: Scene) -> TensorDict:
        out = evaluate_term(self.term, td, scenes)
        value = out[self.name]  # [N]
        g = group_size_of(td)
        means = value.reshape(-1, g).mean(1, keepdim=True)  # [B, 1]
        out.set(self.name, means.expand(-1, g).reshape(-1).to(value.dtype))
        return out

    def __repr__(self) -> str:
        return f"GroupMean({self.term!r})"

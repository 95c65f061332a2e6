"""Reward terms: the PDM score, the world-model exploration bonus, the safety gate, plug-in loading.

Every term follows one contract (`explorevla_rl.rewards.base`): ``term(td [N], scenes [N]) -> [N]``
float32 with a ``name``. `RewardModule` composes terms into the env's ``("next", "reward")`` and
writes each part under ``("next", "reward_terms", name)``.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from explorevla_rl.rewards import RewardModule
    >>> def progress(td, scenes):
    ...     return td["action"][:, -1, 0]  # forward distance of the last pose (m)
    >>> progress.name = "progress"
    >>> out = RewardModule([progress])(TensorDict(action=torch.ones(2, 8, 3), batch_size=[2]), None)
    >>> out["reward"].shape, out["reward"].flatten().tolist(), out["reward_terms", "progress"].tolist()
    (torch.Size([2, 1]), [1.0, 1.0], [1.0, 1.0])
"""

from __future__ import annotations

from explorevla_rl.lazy import lazy_exports

# loaded on first use, so that `plugins` (names of the terms, for the command line) imports no torch
_EXPORTS = {
    "RewardFn": "explorevla_rl.rewards.base",
    "RewardTerm": "explorevla_rl.rewards.base",
    "group_size_of": "explorevla_rl.rewards.base",
    "ExplorationBonus": "explorevla_rl.rewards.bonus",
    "SafetyGatedReward": "explorevla_rl.rewards.gate",
    "GroupMean": "explorevla_rl.rewards.group_mean",
    "RewardModule": "explorevla_rl.rewards.module",
    "RewardParts": "explorevla_rl.rewards.module",
    "PDMReward": "explorevla_rl.rewards.pdm",
    "ENTRY_POINT_GROUP": "explorevla_rl.rewards.plugins",
    "available_reward_terms": "explorevla_rl.rewards.plugins",
    "load_reward_term": "explorevla_rl.rewards.plugins",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

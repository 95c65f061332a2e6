"""Reward terms: the PDM score, the world-model exploration bonus, the safety gate, plug-in loading.

Every term follows one contract (`explorevla_rl.rewards.base`): ``term(td [N], scenes [N]) -> [N]``
float32 with a ``name``. `RewardModule` composes terms into the env's ``("next", "reward")`` and
writes each part under ``("next", "reward_terms", name)``.

Example:
    >>> from explorevla_rl.rewards import RewardModule, SafetyGatedReward
    >>> RewardModule.__name__, SafetyGatedReward.name
    ('RewardModule', 'safety_gated')
"""

from explorevla_rl.rewards.base import RewardFn, RewardTerm, group_size_of
from explorevla_rl.rewards.bonus import ExplorationBonus
from explorevla_rl.rewards.gate import SafetyGatedReward
from explorevla_rl.rewards.module import RewardModule, RewardParts
from explorevla_rl.rewards.pdm import PDMReward
from explorevla_rl.rewards.plugins import ENTRY_POINT_GROUP, available_reward_terms, load_reward_term

__all__ = [
    "ENTRY_POINT_GROUP",
    "ExplorationBonus",
    "PDMReward",
    "RewardFn",
    "RewardModule",
    "RewardParts",
    "RewardTerm",
    "SafetyGatedReward",
    "available_reward_terms",
    "group_size_of",
    "load_reward_term",
]

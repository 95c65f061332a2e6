"""Reward terms: the PDM score, the world-model exploration bonus, the safety gate, plug-in loading.

Every term follows one contract (`explorevla_rl.rewards.base`): ``term(td [N], scenes [N]) -> [N]``
float32 with a ``name``. `RewardModule` composes terms into the env's ``("next", "reward")`` and
writes each part under ``("next", "reward_terms", name)``.

Example:
    >>> from explorevla_rl.rewards import RewardModule, SafetyGatedReward
    >>> RewardModule.__name__, SafetyGatedReward.name
    ('RewardModule', 'safety_gated')
"""

from __future__ import annotations

import importlib

# loaded on first use, so that `plugins` (names of the terms, for the command line) imports no torch
_EXPORTS = {
    "RewardFn": "explorevla_rl.rewards.base",
    "RewardTerm": "explorevla_rl.rewards.base",
    "group_size_of": "explorevla_rl.rewards.base",
    "ExplorationBonus": "explorevla_rl.rewards.bonus",
    "SafetyGatedReward": "explorevla_rl.rewards.gate",
    "RewardModule": "explorevla_rl.rewards.module",
    "RewardParts": "explorevla_rl.rewards.module",
    "PDMReward": "explorevla_rl.rewards.pdm",
    "ENTRY_POINT_GROUP": "explorevla_rl.rewards.plugins",
    "available_reward_terms": "explorevla_rl.rewards.plugins",
    "load_reward_term": "explorevla_rl.rewards.plugins",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))

"""Environments: the one-step scene-replay TorchRL env, its scene samplers, and a gymnasium adapter.

``import explorevla_rl`` registers the gymnasium id ``explorevla_rl/SceneReplay-v0`` (`GYM_ID`).

Example:
    >>> import gymnasium
    >>> import explorevla_rl
    >>> "explorevla_rl/SceneReplay-v0" in gymnasium.registry
    True
"""

from explorevla_rl import GYM_ID
from explorevla_rl.envs.sampling import RandomSampler, SceneSampler, ScenesExhausted, SequentialSampler, Shard
from explorevla_rl.envs.scene_replay import SceneReplayEnv, scene_observation
from explorevla_rl.schema import PADDING_KEY

__all__ = [
    "GYM_ID",
    "PADDING_KEY",
    "RandomSampler",
    "SceneReplayEnv",
    "SceneSampler",
    "ScenesExhausted",
    "SequentialSampler",
    "Shard",
    "scene_observation",
]

"""Environments: the one-step scene-replay TorchRL env, its scene samplers, and a gymnasium adapter.

Importing this package registers the gymnasium id ``explorevla_rl/SceneReplay-v0``.

Example:
    >>> import gymnasium
    >>> import explorevla_rl.envs
    >>> "explorevla_rl/SceneReplay-v0" in gymnasium.registry
    True
"""

import gymnasium

from explorevla_rl.envs.sampling import RandomSampler, SceneSampler, ScenesExhausted, SequentialSampler, Shard
from explorevla_rl.envs.scene_replay import SceneReplayEnv, scene_observation
from explorevla_rl.schema import PADDING_KEY

GYM_ID = "explorevla_rl/SceneReplay-v0"

if GYM_ID not in gymnasium.registry:
    gymnasium.register(id=GYM_ID, entry_point="explorevla_rl.envs.gym_env:SceneReplayGymEnv")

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

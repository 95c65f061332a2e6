"""Environments: the one-step scene-replay TorchRL env, its scene samplers, and a gymnasium adapter.

Importing this package registers the gymnasium id ``explorevla_rl/SceneReplay-v0`` (`GYM_ID`), so that
``gymnasium.make(GYM_ID, scenes=PATH)`` works after ``import explorevla_rl.envs``. Gymnasium >= 1 loads no
plug-ins from entry points (the ``gymnasium.envs`` group was dropped with 1.0), so the registration is the
import of the package that holds the env, not of ``explorevla_rl`` itself.

Example:
    >>> import gymnasium
    >>> import explorevla_rl.envs
    >>> explorevla_rl.envs.GYM_ID in gymnasium.registry
    True
"""

import gymnasium

from explorevla_rl.envs.sampling import RandomSampler, SceneSampler, ScenesExhausted, SequentialSampler, Shard
from explorevla_rl.envs.scene_replay import SceneReplayEnv, scene_observation
from explorevla_rl.schema import PADDING_KEY

#: gymnasium id of the single-scene env (`explorevla_rl.envs.gym_env.SceneReplayGymEnv`)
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

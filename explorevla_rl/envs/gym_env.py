"""A gymnasium view of `SceneReplayEnv` (one scene per episode), registered as
``explorevla_rl/SceneReplay-v0``, for RL stacks other than TorchRL.

Observation: ``Dict(image=Box(uint8 [T+1, 3, H, W]), state=Box(float32 [8]), command=Discrete(4))``;
action: ``Box(float32 [8, 3])`` (the trajectory, rear-axle frame); one step, then ``terminated``.
``info`` holds the scene index and token, and after the step every reward term.

Example:
    >>> import gymnasium
    >>> import numpy as np
    >>> import explorevla_rl.envs  # registers the id
    >>> from explorevla_rl.scenes.scene import Scene
    >>> zero = lambda td, scenes: td["action"][:, 0, 0] * 0
    >>> zero.name = "zero"
    >>> scenes = Scene.blank(image_hw=(4, 4))
    >>> env = gymnasium.make("explorevla_rl/SceneReplay-v0", scenes=scenes, reward=[zero])
    >>> obs, info = env.reset(seed=0)
    >>> obs["image"].shape, obs["state"].shape
    ((2, 3, 4, 4), (8,))
    >>> obs, reward, terminated, truncated, info = env.step(np.zeros((8, 3), dtype=np.float32))
    >>> reward, terminated, truncated, info["zero"]
    (0.0, True, False, 0.0)
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDictBase

from explorevla_rl import schema
from explorevla_rl.envs.scene_replay import SceneReplayEnv


class SceneReplayGymEnv(gymnasium.Env):
    """One-scene gymnasium env over `SceneReplayEnv` (same scenes, same rewards).

    Args:
        scenes: a `SceneDataset`, `Scene` batch or dataset directory. reward, sampling, shard,
            split: as for `SceneReplayEnv`. ``reset(seed=...)`` reseeds the scene draw.

    Example:
        >>> from explorevla_rl.scenes.scene import Scene
        >>> one = lambda td, scenes: td["action"][:, 0, 0] * 0 + 1
        >>> one.name = "one"
        >>> SceneReplayGymEnv(Scene.blank(image_hw=(4, 4)), reward=[one]).action_space.shape
        (8, 3)
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's class attribute)

    def __init__(self, scenes: object, *, reward: object = None, sampling: str = "random",
                 shard: object = None, split: str | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None:
            raise ValueError(f"SceneReplayGymEnv has no render modes, got render_mode={render_mode!r}")
        self.env = SceneReplayEnv(scenes, reward=reward, num_scenes=1, group_size=1, sampling=sampling,
                                  shard=shard, split=split)
        image_shape = tuple(self.env.observation_spec[schema.IMAGE_KEY].shape[1:])
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, shape=image_shape, dtype=np.uint8),
            "state": spaces.Box(-np.inf, np.inf, shape=(schema.STATE_DIM,), dtype=np.float32),
            "command": spaces.Discrete(len(schema.Command)),
        })
        self.action_space = spaces.Box(-np.inf, np.inf, shape=(schema.NUM_POSES, 3), dtype=np.float32)
        self._td: TensorDictBase | None = None

    @staticmethod
    def _obs(td: TensorDictBase) -> dict[str, Any]:
        return {"image": td.get(schema.IMAGE_KEY)[0].cpu().numpy().copy(),
                "state": td.get(schema.STATE_KEY)[0].cpu().numpy().copy(),
                "command": int(td.get(schema.COMMAND_KEY)[0])}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(seed)
        self._td = self.env.reset()
        index = int(self._td.get(schema.SCENE_INDEX_KEY)[0])
        info = {"scene_index": index, "language_instruction": self._td[schema.LANGUAGE_KEY][0]}
        return self._obs(self._td), info

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        if self._td is None:
            raise RuntimeError("SceneReplayGymEnv.step called before reset()")
        action = torch.as_tensor(np.asarray(action))
        if tuple(action.shape) != (schema.NUM_POSES, 3):
            raise ValueError(f"'action' has shape {tuple(action.shape)}, expected ({schema.NUM_POSES}, 3): a "
                             "trajectory of 8 poses (x, y, heading) in the current rear-axle frame")
        td = self._td.clone()
        td.set(schema.ACTION_KEY, action.to(torch.float32)[None])
        out = self.env.step(td).get("next")
        terms = out.get("reward_terms")
        info: dict[str, Any] = {"scene_index": int(out.get(schema.SCENE_INDEX_KEY)[0])}
        for key, values in terms.items():
            value = values[0]
            info[key] = bool(value) if value.dtype == torch.bool else float(value)
        self._td = None
        return self._obs(out), float(out.get("reward")[0, 0]), True, False, info

"""Baseline policies for the scene-replay env: constant velocity, and the logged expert.

Both are TensorDict modules writing ``"action"`` float32 ``[N, 8, 3]`` (rear-axle frame), so they run
under ``env.rollout`` and the TorchRL collectors like any actor.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from explorevla_rl import schema
    >>> from explorevla_rl.envs.baseline_policies import ConstantVelocityPolicy
    >>> td = TensorDict({schema.STATE_KEY: torch.tensor([[2.0, 0.0, 0, 0, 0, 1, 0, 0]])}, batch_size=[1])
    >>> ConstantVelocityPolicy()(td)[schema.ACTION_KEY][0, :3]
    tensor([[1., 0., 0.],
            [2., 0., 0.],
            [3., 0., 0.]])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from explorevla_rl import schema
from explorevla_rl.envs.source import SceneSource, as_scene_source


class ConstantVelocityPolicy(TensorDictModuleBase):
    """Drive straight on at the current speed: pose k at ``(|v| * k * dt, 0, 0)``.

    Reads the ego velocity from ``STATE_KEY`` (features 0 and 1, body frame).

    Example:
        >>> ConstantVelocityPolicy().out_keys
        ['action']
    """

    def __init__(self, *, interval_s: float = schema.POSE_INTERVAL_S) -> None:
        super().__init__()
        self.in_keys = [schema.STATE_KEY]
        self.out_keys = [schema.ACTION_KEY]
        self.interval_s = float(interval_s)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(schema.STATE_KEY)  # [N, S]
        speed_mps = state[..., :2].norm(dim=-1)  # [N]
        t_s = torch.arange(1, schema.NUM_POSES + 1, dtype=state.dtype, device=state.device) * self.interval_s
        action = torch.zeros(*state.shape[:-1], schema.NUM_POSES, 3, dtype=torch.float32, device=state.device)
        action[..., schema.PoseIndex.X] = speed_mps[..., None] * t_s  # [N, P]
        tensordict.set(schema.ACTION_KEY, action)
        return tensordict


class ExpertPolicy(TensorDictModuleBase):
    """Replay the logged expert trajectory of each row's scene (looked up by ``SCENE_INDEX_KEY``).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from explorevla_rl.scenes.scene import Scene
        >>> expert = ExpertPolicy(Scene.blank())
        >>> expert(TensorDict(scene_index=torch.zeros(2, dtype=torch.long), batch_size=[2]))["action"].shape
        torch.Size([2, 8, 3])
    """

    def __init__(self, scenes: object) -> None:
        super().__init__()
        self.in_keys = [schema.SCENE_INDEX_KEY]
        self.out_keys = [schema.ACTION_KEY]
        self.source: SceneSource = as_scene_source(scenes)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = tensordict.get(schema.SCENE_INDEX_KEY)  # [*batch]
        unique, inverse = torch.unique(index.reshape(-1).cpu(), return_inverse=True)
        expert = self.source.batch(unique.tolist()).expert_poses[inverse]  # [n, P, 3]
        action = expert.reshape(*index.shape, schema.NUM_POSES, 3).to(index.device, torch.float32)
        tensordict.set(schema.ACTION_KEY, action)
        return tensordict

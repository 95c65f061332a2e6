"""Tiny scene factories and a test-only reward term for the env tests."""

from __future__ import annotations

import torch

from explorevla_rl import schema
from explorevla_rl.scenes.scene import Scene, stack_scenes


def tiny_scenes(num: int = 5, *, image_hw: tuple[int, int] = (4, 6)) -> Scene:
    """``num`` blank scenes with distinct, recognisable values: scene i has speed i m/s, command i % 4,
    expert x = i * (k + 1) at pose k, and image pixels equal to i."""
    scenes = []
    for i in range(num):
        s = Scene.blank(token=f"scene_{i}", image_hw=image_hw)
        s.ego_velocity_mps[-1, 0] = float(i)
        s.ego_acceleration_mps2[-1, 1] = 0.5 * i
        s.command = torch.tensor(i % 4)
        s.camera_image.fill_(i)
        s.expert_poses[:, 0] = torch.arange(1, schema.NUM_POSES + 1, dtype=torch.float64) * i
        s.has_expert = torch.tensor(True)
        scenes.append(s)
    return stack_scenes(scenes)


class NegL2ToExpert:
    """Test-only reward term: minus the mean L2 distance of the trajectory to the scene's expert."""

    name = "neg_l2"

    def __call__(self, td, scenes):
        action = td["action"].double()  # [N, P, 3]
        expert = scenes.expert_poses.to(action.device)  # [N, P, 3]
        return -(action[..., :2] - expert[..., :2]).norm(dim=-1).mean(-1).float()

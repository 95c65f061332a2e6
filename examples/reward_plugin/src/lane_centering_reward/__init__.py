"""A reward plug-in for explorevla-rl: keep the trajectory on the route centerline.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from explorevla_rl.scenes.scene import Scene
    >>> from lane_centering_reward import LaneCentering
    >>> scene = Scene.blank(num_centerline=2)
    >>> scene.centerline[:, 0] = torch.tensor([0.0, 100.0], dtype=torch.float64)  # the x axis
    >>> scenes = torch.stack([scene, scene])
    >>> action = torch.zeros(2, 8, 3)
    >>> action[1, :, 1] = 1.0  # 1 m to the left of the centerline
    >>> LaneCentering(scale_m=1.0)(TensorDict(action=action, batch_size=[2]), scenes)
    tensor([1.0000, 0.3679])
"""

from __future__ import annotations

import math

import torch

__all__ = ["LaneCentering", "point_to_polyline_distance_m"]


def point_to_polyline_distance_m(points: torch.Tensor, polyline: torch.Tensor,
                                 valid: torch.Tensor) -> torch.Tensor:
    """Distance of each point to the nearest segment of a polyline (only valid vertices are joined).

    Shapes:
        points [N, P, 2], polyline [N, C, 2], valid bool [N, C] -> [N, P]
    """
    start, end = polyline[:, :-1], polyline[:, 1:]  # [N, C-1, 2]
    seg_ok = valid[:, :-1] & valid[:, 1:]  # [N, C-1]
    d = end - start
    length2 = (d * d).sum(-1).clamp_min(1e-12)  # [N, C-1]
    rel = points[:, :, None, :] - start[:, None]  # [N, P, C-1, 2]
    t = ((rel * d[:, None]).sum(-1) / length2[:, None]).clamp(0.0, 1.0)  # [N, P, C-1]
    nearest = start[:, None] + t[..., None] * d[:, None]  # [N, P, C-1, 2]
    dist = (points[:, :, None, :] - nearest).norm(dim=-1)  # [N, P, C-1]
    dist = dist.masked_fill(~seg_ok[:, None], math.inf)
    return dist.min(-1).values  # [N, P]


class LaneCentering:
    """``exp(-mean distance of the poses to the route centerline / scale_m)``, per row.

    Scenes with no centerline segment score 0. Non-finite trajectories score 0 (the env zeroes them
    anyway).

    Shapes:
        td [N] ("action" [N, 8, 3], rear-axle frame), scenes [N] -> [N] float32
    """

    name = "lane_centering"

    def __init__(self, *, scale_m: float = 1.0) -> None:
        if scale_m <= 0:
            raise ValueError(f"LaneCentering scale_m must be > 0, got {scale_m}")
        self.scale_m = float(scale_m)

    def __call__(self, td, scenes) -> torch.Tensor:
        action = td["action"].to(torch.float64)  # [N, P, 3]
        origin = scenes.ego_pose[..., -1, :].to(action.device)  # [N, 3] global rear axle
        cos, sin = origin[:, 2].cos()[:, None], origin[:, 2].sin()[:, None]
        x = origin[:, None, 0] + cos * action[..., 0] - sin * action[..., 1]  # [N, P]
        y = origin[:, None, 1] + sin * action[..., 0] + cos * action[..., 1]
        points = torch.stack([x, y], -1)  # [N, P, 2]
        centerline = scenes.centerline[..., :2].to(action.device)  # [N, C, 2]
        dist = point_to_polyline_distance_m(points, centerline, scenes.centerline_valid.to(action.device))
        reward = torch.exp(-dist.mean(-1) / self.scale_m)  # [N]
        return torch.nan_to_num(reward, nan=0.0).float()

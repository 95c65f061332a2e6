"""The current camera frame seen from another ego pose: a ground-plane warp, the world model's motion prior.

A world model that must learn from token statistics alone how a trajectory moves the view learns the
sideways part (road edges sweep across the frame) and misses the forward part (a few metres more along
the lane change the frame little beside its own error; `benchmarks/results/world_model.md`). Geometry
knows it already: a pixel below the horizon shows a point of the ground plane, which the ego's pose
``(x m, y m, heading rad)`` at the future frame's time moves to a known pixel; a pixel above it is far
away and turns with the heading only. Warping the current frame that way gives, for any trajectory, the
view it leads to wherever nothing moved and nothing new came into sight; pixels with no source (the
side a turn opens up) are blank and flagged. Objects standing above the ground are warped as if painted
on it: a cue, not a render.

The camera is a pinhole with square pixels, its principal point at the image centre, looking along the
ego's x axis with no pitch or roll: ``hfov_deg``, ``forward_m`` (ahead of the rear axle) and
``height_m`` (above the ground), the synthetic world's camera by default (`SYNTHETIC_CAMERA`).

Example:
    >>> import torch
    >>> from explorevla_rl.world_model.warp import SYNTHETIC_CAMERA, ground_plane_warp
    >>> image = torch.rand(2, 3, 16, 32)
    >>> pose = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.3]])  # standing still; turned 0.3 rad left
    >>> warped, valid = ground_plane_warp(image, pose, camera=SYNTHETIC_CAMERA)
    >>> bool(torch.allclose(warped[0], image[0], atol=1e-5)), bool(valid[0].all())
    (True, True)
    >>> bool(valid[1, :, :4].any()), bool(valid[1, :, -4:].all())  # the left edge opened up, blank
    (False, True)
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from explorevla_rl.scenes.synthetic import render

__all__ = ["FUTURE_POSE_INDEX", "SYNTHETIC_CAMERA", "camera_rays", "ground_plane_warp", "warped_codes"]

#: the synthetic world's front camera: (horizontal field of view deg, forward of the rear axle m, height m)
SYNTHETIC_CAMERA: tuple[float, float, float] = (render.HFOV_DEG, render.CAMERA_X_M, render.CAMERA_Z_M)
#: the future frame is one pose interval ahead (0.5 s, `schema.POSE_INTERVAL_S`): the first pose's time
FUTURE_POSE_INDEX = 0

_MIN_DEPTH = 1e-3  # a ray or point nearer the image plane than this has no projection


def _focal_px(image_hw: tuple[int, int], hfov_deg: float) -> float:
    return (image_hw[1] / 2) / math.tan(math.radians(hfov_deg) / 2)


def camera_rays(
    image_hw: tuple[int, int], hfov_deg: float, *, device: torch.device | str | None = None
) -> torch.Tensor:
    """Each pixel centre's ray in the ego frame (x forward, y left, z up), scaled to 1 along x.

    Shapes:
        -> [H*W, 3], row-major over (row, column)
    """
    h, w = image_hw
    f = _focal_px(image_hw, hfov_deg)
    v, u = torch.meshgrid(
        torch.arange(h, device=device, dtype=torch.float32) + 0.5,
        torch.arange(w, device=device, dtype=torch.float32) + 0.5,
        indexing="ij",
    )
    right, down = (u - w / 2) / f, (v - h / 2) / f  # camera x (right), y (down); camera z = ego x
    return torch.stack([torch.ones_like(u), -right, -down], dim=-1).reshape(-1, 3)


def ground_plane_warp(
    image: torch.Tensor, pose: torch.Tensor, *, camera: tuple[float, float, float]
) -> tuple[torch.Tensor, torch.Tensor]:
    """The frame ``image`` as the camera would see it from the ego pose ``pose`` (in the frame's own ego
    frame), with every pixel below the horizon on the ground plane and every pixel above it at infinity.

    Bilinear sampling (`torch.nn.functional.grid_sample`); a target pixel whose source falls outside the
    frame is 0 and ``valid`` False. ``image`` may be uint8 (returned as float in [0, 255]) or float.

    Shapes:
        image [N, C, H, W], pose [N, 3] (x m, y m, heading rad) -> warped float [N, C, H, W],
        valid bool [N, H, W]
    """
    if image.ndim != 4 or pose.shape != (image.shape[0], 3):
        raise ValueError(
            f"ground_plane_warp takes image [N, C, H, W] and pose [N, 3] (x m, y m, heading rad), "
            f"got {tuple(image.shape)} and {tuple(pose.shape)}"
        )
    hfov_deg, forward_m, height_m = camera
    if not (0.0 < hfov_deg < 180.0 and height_m > 0.0):
        raise ValueError(f"camera must be (hfov_deg in (0, 180), forward_m, height_m > 0), got {camera}")
    n, _, h, w = image.shape
    device = image.device
    pose = pose.to(device=device, dtype=torch.float32)
    rays = camera_rays((h, w), hfov_deg, device=device)  # [HW, 3] target camera, ego axes
    ground = rays[:, 2] < -_MIN_DEPTH  # [HW]: rays that meet the ground
    reach = torch.where(ground, height_m / (-rays[:, 2]).clamp_min(_MIN_DEPTH), torch.zeros_like(rays[:, 0]))
    offset = rays.new_tensor([forward_m, 0.0, 0.0])
    # ground points relative to the target camera, or the ray itself (a direction) above the horizon
    target = torch.where(ground[:, None], reach[:, None] * rays, rays)  # [HW, 3]
    cos, sin = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])  # [N]
    x = cos[:, None] * (target[:, 0] + forward_m) - sin[:, None] * target[:, 1]  # [N, HW] in source ego
    y = sin[:, None] * (target[:, 0] + forward_m) + cos[:, None] * target[:, 1]
    z = target[:, 2].expand(n, -1)
    on_ground = ground[None]
    x = torch.where(on_ground, x + pose[:, :1] - offset[0], x - cos[:, None] * forward_m)
    y = torch.where(on_ground, y + pose[:, 1:2], y - sin[:, None] * forward_m)
    # source camera: depth along ego x, then the pinhole
    f = _focal_px((h, w), hfov_deg)
    depth = x.clamp_min(_MIN_DEPTH)
    u = w / 2 - f * y / depth  # [N, HW] pixels
    v = h / 2 - f * z / depth
    grid = torch.stack([2 * u / w - 1, 2 * v / h - 1], dim=-1).view(n, h, w, 2)
    valid = (x > _MIN_DEPTH).view(n, h, w) & (grid.abs() <= 1).all(-1)
    warped = F.grid_sample(image.float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return warped * valid[:, None], valid


@torch.no_grad()
def warped_codes(
    tokenizer: torch.nn.Module,
    current_image: torch.Tensor,
    trajectories: torch.Tensor,
    *,
    camera: tuple[float, float, float],
) -> torch.Tensor:
    """The tokenizer's RGB codes of the current frame warped to each trajectory's pose at the future frame's
    time (`FUTURE_POSE_INDEX`); ``tokenizer`` is an `ImageTokenizer` (anything with ``encode_rgb``).

    Shapes:
        current_image uint8 [B, 3, H, W], trajectories [B, G, P, 3] -> int64 [B, G, M]
    """
    B, G = trajectories.shape[:2]
    pose = trajectories[:, :, FUTURE_POSE_INDEX].flatten(0, 1)  # [B*G, 3]
    warped, _ = ground_plane_warp(current_image.repeat_interleave(G, 0), pose, camera=camera)
    frames = warped.round().clamp(0, 255).to(torch.uint8)  # [B*G, 3, H, W]
    return tokenizer.encode_rgb(frames).view(B, G, -1)

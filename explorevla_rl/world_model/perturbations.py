"""The paper's two trajectory perturbations (Table 3) and the L2 error, as pure batched functions.

* speed change: the same path, travelled ``factor`` times as far at every pose (arc-length resampling of
  the polyline through the origin and the poses; beyond the last pose it extends along the last segment);
* direction change: a different path, the whole trajectory rotated by ``angle_rad`` about the rear axle
  (positions rotated, headings shifted);
* lateral shift: the same path moved sideways by ``offset_m`` (to the left for > 0) in the current
  rear-axle frame, headings kept (the counterfactual of `eval-world-model`'s action sensitivity).

Example:
    >>> import torch
    >>> from explorevla_rl.world_model.perturbations import direction_change, l2_error, speed_change
    >>> straight = torch.stack([torch.arange(1, 9.0) * 2, torch.zeros(8), torch.zeros(8)], -1)  # [8, 3]
    >>> speed_change(straight, torch.tensor(1.5))[:2, 0].tolist()
    [3.0, 6.0]
    >>> turned = direction_change(straight, torch.tensor(0.1))
    >>> faster = speed_change(straight, torch.tensor(2.0))
    >>> round(float(turned[0, 2]), 3), round(float(l2_error(straight, faster)), 3)
    (0.1, 9.0)
    >>> lateral_shift(straight, torch.tensor(1.5))[0].tolist()
    [2.0, 1.5, 0.0]
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "direction_change",
    "l2_error",
    "lateral_shift",
    "sample_direction_angles",
    "sample_speed_factors",
    "speed_change",
]


def speed_change(poses: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """Move along the same path ``factor`` times as far (factor 1 is the identity).

    Shapes:
        poses [..., P, 3] (x, y, heading, rear-axle frame), factor [...] -> [..., P, 3]
    """
    origin = poses.new_zeros(*poses.shape[:-2], 1, 3)
    pts = torch.cat([origin, poses], dim=-2)  # [..., P+1, 3]
    seg = (pts[..., 1:, :2] - pts[..., :-1, :2]).norm(dim=-1).clamp(min=1e-6)  # [..., P]
    s = torch.cat([seg.new_zeros(*seg.shape[:-1], 1), seg.cumsum(-1)], dim=-1)  # [..., P+1]
    target = s[..., 1:] * factor[..., None].to(s.dtype)  # [..., P]
    P = poses.shape[-2]
    j = torch.searchsorted(s.contiguous(), target.contiguous(), right=True).clamp(1, P)  # segment end index
    s0, s1 = s.gather(-1, j - 1), s.gather(-1, j)
    w = ((target - s0) / (s1 - s0)).unsqueeze(-1)  # [..., P, 1]; > 1 extrapolates along the last segment
    idx = lambda k: k.unsqueeze(-1).expand(*k.shape, 3)  # noqa: E731
    p0, p1 = pts.gather(-2, idx(j - 1)), pts.gather(-2, idx(j))
    out = p0 + w * (p1 - p0)
    beyond = (target > s[..., -1:]).unsqueeze(-1)
    return torch.where(beyond, torch.cat([out[..., :2], p1[..., 2:]], dim=-1), out)


def direction_change(poses: torch.Tensor, angle_rad: torch.Tensor) -> torch.Tensor:
    """Rotate the trajectory about the rear axle by ``angle_rad`` (counter-clockwise = to the left).

    Shapes:
        poses [..., P, 3], angle_rad [...] -> [..., P, 3]
    """
    a = angle_rad[..., None].to(poses.dtype)
    c, s = torch.cos(a), torch.sin(a)
    x, y, h = poses.unbind(-1)
    return torch.stack([c * x - s * y, s * x + c * y, h + a], dim=-1)


def lateral_shift(poses: torch.Tensor, offset_m: torch.Tensor) -> torch.Tensor:
    """Move every pose ``offset_m`` along the current rear-axle frame's y axis (left for > 0).

    Shapes:
        poses [..., P, 3], offset_m [...] -> [..., P, 3]
    """
    shift = torch.zeros_like(poses)
    shift[..., 1] = offset_m[..., None].to(poses.dtype)
    return poses + shift


def l2_error(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean over poses of the Euclidean position error (metres). Shapes: [..., P, 3] x 2 -> [...]."""
    return (a[..., :2] - b[..., :2]).norm(dim=-1).mean(-1)


def sample_speed_factors(
    shape: tuple[int, ...], *, low: float = 0.3, high: float = 0.6, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Speed factors ``1 -/+ U(low, high)`` (slower or faster with equal odds). Shapes: -> float64 shape."""
    delta = low + (high - low) * torch.rand(shape, generator=generator, dtype=torch.float64)
    sign = torch.where(torch.rand(shape, generator=generator) < 0.5, -1.0, 1.0).double()
    return 1.0 + sign * delta


def sample_direction_angles(
    shape: tuple[int, ...],
    *,
    low_rad: float = math.radians(6.0),
    high_rad: float = math.radians(15.0),
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Rotation angles ``+/- U(low_rad, high_rad)``. Shapes: -> float64 shape."""
    mag = low_rad + (high_rad - low_rad) * torch.rand(shape, generator=generator, dtype=torch.float64)
    sign = torch.where(torch.rand(shape, generator=generator) < 0.5, -1.0, 1.0).double()
    return sign * mag

"""Counterfactual futures for stage 1: other trajectories of a scene and the frames they lead to.

Logged data holds one future per scene, the expert's, and in the synthetic world (and in most logs) the
expert trajectory is nearly predictable from the frames and the ego status, so a world model trained on
it alone can ignore its trajectory input. Where a renderer can draw the future for any trajectory (the
synthetic world's `render_future`), stage 1 can add futures of counterfactual trajectories so that the
model must read the trajectory. Two kinds are drawn: *speed* counterfactuals (the same path driven slower
or faster, the variation that real driving logs are full of) and, with ``max_shift_m > 0``, *lateral
shifts* (the path moved sideways, headings kept: the ego a little left or right of where it drove).
Turning away from the path (a direction change: a new heading) stays out of the training distribution,
which is what the exploration bonus should flag.

Example:
    >>> import torch
    >>> from explorevla_rl.world_model.counterfactuals import counterfactual_trajectories
    >>> expert = torch.stack([torch.arange(1, 9.0) * 4, torch.zeros(8), torch.zeros(8)], -1)[None]
    >>> cf = counterfactual_trajectories(expert, per_scene=3, max_shift_m=2.0,
    ...                                  generator=torch.Generator().manual_seed(0))
    >>> cf.shape, bool((cf[..., 1].abs() <= 2.0).all()), bool((cf[..., 2] == 0).all())
    (torch.Size([1, 3, 8, 3]), True, True)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from explorevla_rl.world_model.perturbations import direction_change, lateral_shift, speed_change

__all__ = ["counterfactual_trajectories", "render_counterfactuals"]

RenderFn = Callable[..., tuple[torch.Tensor, torch.Tensor]]


def counterfactual_trajectories(
    expert: torch.Tensor,
    *,
    per_scene: int,
    speed_range: tuple[float, float] = (0.5, 1.6),
    max_angle_rad: float = 0.0,
    max_shift_m: float = 0.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Draw ``per_scene`` counterfactuals of each expert trajectory: speed factor ~ U(speed_range),
    then, if ``max_angle_rad > 0``, a rotation ~ U(-max, max) and, if ``max_shift_m > 0``, a lateral shift
    ~ U(-max, max) metres.

    Shapes:
        expert [N, P, 3] -> [N, per_scene, P, 3] (same dtype)
    """
    n = expert.shape[0]
    lo, hi = speed_range
    if not 0.0 <= lo <= hi:
        raise ValueError(f"speed_range must satisfy 0 <= low <= high, got {speed_range}")
    factor = lo + (hi - lo) * torch.rand(n, per_scene, generator=generator, dtype=torch.float64)
    many = expert.double()[:, None].expand(n, per_scene, -1, -1)  # [N, k, P, 3]
    out = speed_change(many, factor)
    if max_angle_rad > 0:
        angle = (2 * torch.rand(n, per_scene, generator=generator, dtype=torch.float64) - 1) * max_angle_rad
        out = direction_change(out, angle)
    if max_shift_m > 0:
        shift = (2 * torch.rand(n, per_scene, generator=generator, dtype=torch.float64) - 1) * max_shift_m
        out = lateral_shift(out, shift)
    return out.to(expert.dtype)


def render_counterfactuals(
    scenes: Sequence, trajectories: torch.Tensor, *, render_fn: RenderFn | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render the future frame (0.5 s ahead) of every counterfactual trajectory.

    ``scenes[i]`` is an unbatched `Scene`; ``render_fn(scene, trajectory [P, 3]) -> (rgb, depth)`` defaults
    to `explorevla_rl.scenes.synthetic.render.render_future` (synthetic scenes: their map and agents).

    Shapes:
        trajectories [N, k, P, 3] -> rgb uint8 [N, k, 3, H, W], depth_m float32 [N, k, H, W]
    """
    if render_fn is None:
        from explorevla_rl.scenes.synthetic.render import render_future as render_fn
    if len(scenes) != trajectories.shape[0]:
        raise ValueError(f"{len(scenes)} scenes but trajectories for {trajectories.shape[0]}")
    rgb, depth = [], []
    for i, scene in enumerate(scenes):
        frames = [render_fn(scene, trajectories[i, j]) for j in range(trajectories.shape[1])]
        rgb.append(torch.stack([f[0] for f in frames]))
        depth.append(torch.stack([f[1].float() for f in frames]))
    return torch.stack(rgb), torch.stack(depth)

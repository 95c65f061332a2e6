"""A planner whose plans are replaced by their polynomial fit in time: the no-RL control of smoothing.

A stage-1 planner that regresses each pose on its own leaves pose-to-pose jitter in its plans (on the
synthetic world, a last pose that falls short and fails NAVSIM's comfort check). `KinematicNoise` with
``smoothing_std > 0`` lets GRPO learn a step towards the plan's polynomial fit; `FittedPlanner` takes the
whole step for every scene, with no learning, so that a table can show how much of a stage-2 gain a
deterministic smoother alone would give.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from explorevla_rl import schema
from explorevla_rl.policies import functional as PF

__all__ = ["FittedPlanner"]


class FittedPlanner(nn.Module):
    """``plan = F @ planner's plan``: every axis replaced by its degree-``degree`` least-squares polynomial in
    time through the current pose (`functional.polynomial_fit_matrix`); the log-std is the planner's.

    ``config`` is the planner's (checkpoints, privileged-agent wiring). Nothing here trains.

    Example:
        >>> import torch
        >>> from torch import nn
        >>> from explorevla_rl.policies.fitted import FittedPlanner
        >>> class Jittery(nn.Module):  # any planner with the unified model's `plan` signature
        ...     def plan(self, image, state, command):
        ...         loc = torch.zeros(state.shape[0], 8, 3)
        ...         loc[..., 0] = 2.5 * torch.arange(1.0, 9.0)          # 5 m/s ...
        ...         loc[..., -1, 0] -= 2.0                               # ... with a last pose 2 m short
        ...         return loc, torch.zeros_like(loc)
        >>> image, state = torch.zeros(1, 2, 3, 4, 4, dtype=torch.uint8), torch.zeros(1, 8)
        >>> loc, _ = FittedPlanner(Jittery(), degree=2).plan(image, state, torch.tensor([1]))
        >>> speeds = torch.diff(loc[0, :, 0], prepend=torch.zeros(1)) / 0.5   # m/s per segment
        >>> bool((torch.diff(speeds, n=2).abs() < 1e-4).all())               # a constant deceleration now
        True
    """

    def __init__(self, planner: nn.Module, *, degree: int = PF.SMOOTHING_DEGREE,
                 interval_s: float = schema.POSE_INTERVAL_S) -> None:
        super().__init__()
        if not callable(getattr(planner, "plan", None)):
            raise TypeError(f"{type(planner).__name__} has no plan(image, state, command) -> (loc, log_std)")
        self.planner = planner.requires_grad_(False).eval()
        self.degree, self.interval_s = int(degree), float(interval_s)
        fit = PF.pose_fit_matrix(schema.NUM_POSES, self.interval_s, degree=self.degree)  # [P, P]
        self.register_buffer("fit", fit, persistent=False)

    @property
    def config(self) -> Any:
        return getattr(self.planner, "config", None)

    def train(self, mode: bool = True) -> FittedPlanner:
        super().train(mode)
        self.planner.eval()
        return self

    @torch.no_grad()
    def plan(self, image: torch.Tensor, state: torch.Tensor,
             command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Shapes: image [N, T+1, 3, H, W], state [N, S], command [N] -> loc, log_std [N, P, 3]."""
        loc, log_std = self.planner.plan(image, state, command)  # [N, P, 3] each
        if loc.shape[-2] != self.fit.shape[0]:
            raise ValueError(f"the planner planned {loc.shape[-2]} poses; FittedPlanner fits "
                             f"{self.fit.shape[0]} (schema.NUM_POSES)")
        return (self.fit.to(loc.dtype) @ loc), log_std  # [P, P] @ [N, P, 3] -> [N, P, 3]

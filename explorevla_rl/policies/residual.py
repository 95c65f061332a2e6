"""A frozen planner plus a small learned correction in a noise model's coefficient space.

GRPO that updates the whole planner moves every scene's plan a little in directions its noisy gradient
happens to point, and the expected-reward direction is small beside that noise
(`benchmarks/results/training.md`). `ResidualPlanner` keeps the stage-1 planner frozen and learns only
a head from the observed state to ``K`` coefficients of a noise model's basis (for the kinematic noise:
smooth speed and direction offsets along the planned path), added to the frozen plan. The head's last
layer starts at zero, so the residual planner starts as the stage-1 planner exactly, and its samples and
log-probs use the same basis: exploration and correction live in one low-dimensional space.

Example:
    >>> import torch
    >>> from torch import nn
    >>> from explorevla_rl.policies.noise import KinematicNoise
    >>> from explorevla_rl.policies.residual import ResidualPlanner
    >>> class Straight(nn.Module):  # any planner with the unified model's `plan` signature
    ...     def plan(self, image, state, command):
    ...         loc = torch.zeros(state.shape[0], 8, 3)
    ...         loc[..., 0] = torch.arange(1.0, 9.0) * state[:, :1] * 0.5   # keeps its speed
    ...         return loc, torch.zeros_like(loc)
    >>> residual = ResidualPlanner(Straight(), KinematicNoise(explore_direction=False))
    >>> state = torch.tensor([[6.0, 0, 0, 0, 0, 1, 0, 0]])
    >>> image, command = torch.zeros(1, 2, 3, 4, 4, dtype=torch.uint8), torch.tensor([1])
    >>> loc, _ = residual.plan(image, state, command)
    >>> float(loc[0, -1, 0])                       # the frozen plan, unchanged at the start
    24.0
    >>> _ = residual.head[-1].bias.data.copy_(torch.tensor([-1.0, 0.0]))   # one std (1 m/s) slower by 4 s
    >>> round(float(residual.plan(image, state, command)[0][0, -1, 0].detach()), 2)
    22.0
    >>> sorted(n for n, p in residual.named_parameters() if p.requires_grad)[:2]
    ['head.0.bias', 'head.0.weight']
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from explorevla_rl import schema
from explorevla_rl.policies.noise import NoiseModel

__all__ = ["ResidualPlanner"]


class ResidualPlanner(nn.Module):
    """``plan = frozen planner's plan + noise.basis(plan) @ head(state)``; only the head trains.

    Args:
        planner: anything with ``plan(image, state, command) -> (loc [N, P, 3], log_std [N, P, 3])``
            (normally the stage-1 `UnifiedModel`); frozen and kept in eval mode.
        noise: the noise model whose ``K`` coefficients the head outputs (and the actor explores in).
        hidden: width of the head's hidden layer.
        reads_plan: the head also reads the frozen plan's poses (``[N, P * 3]``, divided by
            `schema.PLAN_FEATURE_SCALES`): what the planner saw in the frames, summarised, so the
            correction can depend on the scene (how sharp the turn ahead is), not only on the ego status.
        perception: the head also reads the agents ahead as this network sees them in the frames
            (``perception(image, ego status) -> [N, 5]``, `explorevla_rl.world_model.AgentPerception`,
            divided by `schema.PRIVILEGED_AGENT_SCALES`); frozen and kept in eval mode. The policy stays
            camera-only: the network reads the frames and the ego status, never the logged agents.

    The head reads the state the planner reads (``[N, S]``, the ego status and, for a
    ``ModelConfig.privileged_agents`` planner, the privileged agent features), divided by
    `schema.STATE_FEATURE_SCALES` (and `schema.PRIVILEGED_AGENT_SCALES`) to bring it to order 1. ``config``
    is the planner's, so checkpoints and the privileged-agent wiring see the planner. The head's outputs
    are in units of the noise model's stds (``noise.std``): a speed offset in m/s and a direction offset in
    rad differ in scale a hundredfold, and in std units one learning rate moves each by a share of what
    its axis explores.

    Example:
        >>> import torch
        >>> from torch import nn
        >>> from explorevla_rl.policies.noise import KinematicNoise
        >>> class Still(nn.Module):
        ...     def plan(self, image, state, command):
        ...         return torch.zeros(state.shape[0], 8, 3), torch.zeros(state.shape[0], 8, 3)
        >>> residual = ResidualPlanner(Still(), KinematicNoise(explore_direction=False), hidden=4)
        >>> loc, _ = residual.plan(torch.zeros(2, 2, 3, 4, 4, dtype=torch.uint8), torch.zeros(2, 8),
        ...                        torch.ones(2, dtype=torch.long))
        >>> loc.shape, float(loc.abs().max()), sum(p.numel() for p in residual.head.parameters())
        (torch.Size([2, 8, 3]), 0.0, 46)
    """

    def __init__(self, planner: nn.Module, noise: NoiseModel, *, hidden: int = 32,
                 reads_plan: bool = False, perception: nn.Module | None = None) -> None:
        super().__init__()
        if not callable(getattr(planner, "plan", None)):
            raise TypeError(f"{type(planner).__name__} has no plan(image, state, command) -> (loc, log_std)")
        if hidden < 1:
            raise ValueError(f"hidden={hidden} must be >= 1")
        self.planner = planner.requires_grad_(False).eval()
        self.noise = noise
        config = getattr(planner, "config", None)
        privileged = schema.reads_privileged_agents(planner)
        scales = (*schema.STATE_FEATURE_SCALES, *(schema.PRIVILEGED_AGENT_SCALES if privileged else ()))
        state_dim = getattr(config, "input_state_dim", len(scales))
        if state_dim != len(scales):
            raise ValueError(f"{type(planner).__name__} reads a state of {state_dim} features; the residual "
                             f"head knows the scales of {len(scales)} (schema.STATE_FEATURES"
                             f"{' + PRIVILEGED_AGENT_FEATURES' if privileged else ''})")
        if perception is not None and privileged:
            raise ValueError(f"{type(planner).__name__} reads the privileged agent features, so the head "
                             "already reads the true agents; give perception= to a camera-only planner")
        self.perception = None if perception is None else perception.requires_grad_(False).eval()
        self.register_buffer("state_scale", torch.tensor(scales), persistent=False)
        self.register_buffer("agent_scale", torch.tensor(schema.PRIVILEGED_AGENT_SCALES), persistent=False)
        self.register_buffer("plan_scale", torch.tensor(schema.PLAN_FEATURE_SCALES), persistent=False)
        self.reads_plan = reads_plan
        in_dim = (state_dim + (schema.NUM_POSES * 3 if reads_plan else 0)
                  + (schema.PRIVILEGED_AGENTS_DIM if perception is not None else 0))
        self.head = nn.Sequential(nn.Linear(in_dim, hidden), nn.Tanh(),
                                  nn.Linear(hidden, noise.num_coefficients))  # [N, in_dim] -> [N, K]
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    @property
    def config(self) -> Any:
        return getattr(self.planner, "config", None)

    def train(self, mode: bool = True) -> ResidualPlanner:
        super().train(mode)
        self.planner.eval()  # frozen: dropout and the like stay off
        if self.perception is not None:
            self.perception.eval()
        return self

    def plan(self, image: torch.Tensor, state: torch.Tensor,
             command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Shapes: image [N, T+1, 3, H, W], state [N, S], command [N] -> loc, log_std [N, P, 3]."""
        with torch.no_grad():
            base, log_std = self.planner.plan(image, state, command)  # [N, P, 3] each
        features = state.to(self.state_scale.dtype) / self.state_scale  # [N, S]
        if self.reads_plan:
            if base.shape[-2] != schema.NUM_POSES:
                raise ValueError(f"the planner planned {base.shape[-2]} poses; a head that reads the plan "
                                 f"reads {schema.NUM_POSES} (schema.NUM_POSES)")
            plan = (base.to(features.dtype) / self.plan_scale).flatten(1)  # [N, P, 3] -> [N, P * 3]
            features = torch.cat([features, plan], dim=-1)  # [N, S + P * 3]
        if self.perception is not None:
            with torch.no_grad():
                agents = self.perception(image, state[:, : schema.STATE_DIM])  # [N, 5], m, m/s, count
            agents = agents.to(features.dtype) / self.agent_scale  # [N, 5], order 1
            features = torch.cat([features, agents], dim=-1)  # [N, in_dim]
        unit = self.head(features)  # [N, K], in exploration stds
        coefficients = unit.to(base.dtype) * self.noise.std(base, log_std.exp())  # [N, K]
        return self.noise.perturb(base, coefficients), log_std

"""`ProbeSet`: a fixed probe of a GRPO run, so that its learning curve measures the policy, not the draw.

The per-step training reward averages the scenes each step happens to draw, so it moves with the draw as
much as with the policy. A probe scores the same scenes with the same standard-normal noise every time:
G samples per scene through the policy's noise model and the planned mean, under the run's reward.
Differences between two probes are differences of the policy alone.

Example:
    >>> import torch
    >>> from torch import nn
    >>> from explorevla_rl.policies import make_trajectory_actor
    >>> from explorevla_rl.rewards import RewardModule
    >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
    >>> class Planner(nn.Module):
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.head = nn.Linear(8, 24)
    ...     def plan(self, image, state, command):
    ...         return self.head(state).view(-1, 8, 3), torch.zeros(state.shape[0], 8, 3)
    >>> forward = lambda td, scenes: td["action"][:, -1, 0]        # a toy quality term
    >>> forward.name = forward.quality_entry = "progress"
    >>> scenes = stack_scenes([Scene.blank(token=f"s{i}", image_hw=(8, 8)) for i in range(3)])
    >>> probe = ProbeSet(scenes, RewardModule([forward]), group_size=4, seed=0)
    >>> actor = make_trajectory_actor(Planner())
    >>> first, again = probe(actor), probe(actor)
    >>> sorted(first)[:3], first == again                          # same policy, same numbers
    (['probe/plan_quality', 'probe/plan_reward', 'probe/quality'], True)
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from explorevla_rl import schema
from explorevla_rl.envs.scene_replay import scene_observation
from explorevla_rl.policies.distribution import action_from_noise, noise_shape_of
from explorevla_rl.scenes.scene import Scene

__all__ = ["ProbeSet"]


class ProbeSet:
    """Score a policy on fixed scenes with fixed noise: ``probe(actor) -> {"probe/...": float}``.

    Args:
        scenes: the probe scenes ``[B]`` (e.g. the first 32 of the training split).
        reward: the run's reward (a `RewardModule`); its running normalizers are not moved by a probe.
        group_size: samples per scene (G).
        seed: seeds the standard-normal noise, drawn once and reused by every call.
        device: where the probe runs (the policy's device).

    Returns (means over the probe): ``probe/reward`` of the samples, ``probe/reward_best_of_group`` (the
    best sample of each scene), ``probe/plan_reward`` of the planned mean, and ``probe/quality`` /
    ``probe/plan_quality``, the reward's quality part (`RewardModule.parts`, e.g. the PDMS) of both, when
    the reward has one.

    Example:
        >>> from explorevla_rl.scenes.scene import Scene
        >>> ProbeSet(Scene.blank(), None, group_size=2, seed=0).num_scenes
        1
    """

    def __init__(self, scenes: Scene, reward: Any, *, group_size: int, seed: int,
                 device: torch.device | str | None = None) -> None:
        if scenes.batch_dims == 0:
            scenes = scenes.unsqueeze(0)
        if group_size < 1:
            raise ValueError(f"group_size must be >= 1, got {group_size}")
        self.scenes = scenes if device is None else scenes.to(device)
        self.reward, self.group_size, self.seed = reward, int(group_size), int(seed)
        b = self.num_scenes
        obs = scene_observation(self.scenes)  # [B]
        obs.set(schema.SCENE_INDEX_KEY, torch.arange(b))
        self.plan_obs = obs.set(schema.GROUP_ID_KEY, torch.arange(b))  # one group per scene
        self.sample_obs = obs.repeat_interleave(self.group_size, dim=0)  # [B*G], groups adjacent
        self.sample_scenes = self.scenes.repeat_interleave(self.group_size, dim=0)
        self._eps: torch.Tensor | None = None

    @property
    def num_scenes(self) -> int:
        return int(self.scenes.batch_size[0])

    def _noise(self, dist: Any) -> torch.Tensor:
        shape = (*dist.batch_shape, *noise_shape_of(dist))
        if self._eps is None or self._eps.shape != shape:
            generator = torch.Generator().manual_seed(self.seed)
            self._eps = torch.randn(shape, generator=generator, dtype=dist.mean.dtype)  # [B*G, K]
        return self._eps.to(dist.mean.device)

    def _score(self, rows: TensorDictBase, scenes: Scene) -> tuple[torch.Tensor, torch.Tensor | None]:
        out = self.reward(rows, scenes)
        quality = self.reward.parts(out["reward_terms"]).quality
        return out["reward"].reshape(-1).float(), None if quality is None else quality.reshape(-1).float()

    @torch.no_grad()
    def __call__(self, actor: Any) -> dict[str, float]:
        device = next(iter(actor.parameters())).device
        was_training = actor.training
        actor.eval()
        normalizers = [n for n in _normalizers(self.reward) if getattr(n, "training", False)]
        for n in normalizers:
            n.training = False
        try:
            with set_exploration_type(ExplorationType.RANDOM):
                rows = self.sample_obs.to(device)
                dist = actor.get_dist(rows)
                rows.set(schema.ACTION_KEY, action_from_noise(dist, self._noise(dist)).float())  # [B*G, P, 3]
                plan = self.plan_obs.to(device)
                mean = dist.mean[:: self.group_size]  # [B, P, 3]
                plan.set(schema.ACTION_KEY, mean.float())
            reward, quality = self._score(rows, self.sample_scenes.to(device))
            plan_reward, plan_quality = self._score(plan, self.scenes.to(device))
        finally:
            for n in normalizers:
                n.training = True
            if was_training:
                actor.train()
        best = reward.reshape(self.num_scenes, self.group_size).max(dim=1).values  # [B]
        out = {"probe/reward": float(reward.mean()), "probe/reward_best_of_group": float(best.mean()),
               "probe/plan_reward": float(plan_reward.mean())}
        if quality is not None:
            out["probe/quality"] = float(quality.mean())
            out["probe/plan_quality"] = float(plan_quality.mean())
        return out


def _normalizers(reward: Any) -> list[Any]:
    """The entropy normalizers inside a reward module's terms (running ones move when called)."""
    out = []
    for term in getattr(reward, "terms", ()):
        for part in (term, getattr(term, "bonus", None)):
            normalizer = getattr(part, "normalizer", None)
            if normalizer is not None:
                out.append(normalizer)
    return out

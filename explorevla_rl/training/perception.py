"""Train `AgentPerception` on the logged agents of the training scenes, and measure it.

The inputs are what the policy observes (`explorevla_rl.envs.scene_replay.scene_observation`: the front
frames and the ego status), the targets the scenes' privileged agent features
(`explorevla_rl.scenes.privileged.agent_features`), standardized by their training-set mean and std; the
loss is their mean squared error, AdamW at a constant rate over ``epochs`` shuffled passes. Quality: the
coefficient of determination R^2 of each feature (`functional.r_squared`).

Example:
    >>> from explorevla_rl.scenes.scene import stack_scenes
    >>> from explorevla_rl.scenes.synthetic.world import generate_scene
    >>> from explorevla_rl.training.perception import train_agent_perception, perception_quality
    >>> from explorevla_rl.world_model.agent_perception import AgentPerceptionConfig
    >>> scenes = stack_scenes([generate_scene(seed=s, road_type="straight", image_hw=(16, 32))
    ...                        for s in range(4)])
    >>> net = train_agent_perception(scenes, AgentPerceptionConfig(image_hw=(16, 32), channels=(4, 4),
    ...                              hidden=8), epochs=1, batch_size=2)
    >>> sorted(perception_quality(net, scenes))[:2]
    ['r2_agent_0_closing_speed_mps', 'r2_agent_0_distance_m']
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch

from explorevla_rl import schema
from explorevla_rl.envs.scene_replay import scene_observation
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scenes.privileged import agent_features
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.training.functional import r_squared
from explorevla_rl.world_model.agent_perception import AgentPerception, AgentPerceptionConfig
from explorevla_rl.world_model.checkpoint import save_agent_perception

__all__ = ["perception_inputs", "perception_quality", "split_quality", "train_agent_perception",
           "train_perception_checkpoint"]


def perception_inputs(scenes: Scene) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What `AgentPerception` reads and what it should say, for a scene batch.

    Shapes: scenes [N] -> image uint8 [N, T+1, 3, H, W], state [N, S], agents float32 [N, 5]
    """
    obs = scene_observation(scenes)
    return obs[schema.IMAGE_KEY], obs[schema.STATE_KEY], agent_features(scenes)


def train_agent_perception(scenes: Scene, config: AgentPerceptionConfig | None = None, *, epochs: int = 30,
                           batch_size: int = 64, learning_rate: float = 2e-3, weight_decay: float = 1e-3,
                           seed: int = 0, device: torch.device | str = "cpu") -> AgentPerception:
    """An `AgentPerception` fitted to the logged agents of ``scenes`` (frozen, in eval mode).

    ``config`` defaults to the frames' own size. The shuffles and the initial weights come from ``seed``
    alone (a private generator; the global RNG state is restored afterwards).

    Shapes: scenes [N] (the training scenes)
    """
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"epochs={epochs} and batch_size={batch_size} must both be >= 1")
    if learning_rate <= 0:
        raise ValueError(f"learning_rate={learning_rate} must be > 0")
    image, state, agents = perception_inputs(scenes)
    n = image.shape[0]
    if n < 2:
        raise ValueError(f"training the agent perception needs two or more scenes, got {n}")
    config = config or AgentPerceptionConfig(image_hw=tuple(image.shape[-2:]))
    device = torch.device(device)
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        net = AgentPerception(config).to(device)
        generator = torch.Generator().manual_seed(seed)
        mean, std = agents.mean(0), agents.std(0).clamp_min(1e-6)  # [5] each
        net.target_mean.copy_(mean)
        net.target_std.copy_(std)
        target = ((agents - mean) / std).to(device)  # [N, 5], standardized
        image, state = image.to(device), state.to(device)
        optimizer = torch.optim.AdamW(net.parameters(), lr=learning_rate, weight_decay=weight_decay)
        net.train()
        for _ in range(epochs):
            order = torch.randperm(n, generator=generator).to(device)
            for start in range(0, n, batch_size):
                rows = order[start:start + batch_size]
                loss = (net.standardized(image[rows], state[rows]) - target[rows]).square().mean()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
    return net.requires_grad_(False).eval()


@torch.no_grad()
def perception_quality(net: AgentPerception, scenes: Scene, *, batch_size: int = 256) -> dict[str, float]:
    """R^2 of each predicted agent feature on ``scenes``, under ``"r2_<feature name>"``."""
    image, state, agents = perception_inputs(scenes)
    device = net.target_mean.device
    predicted = torch.cat([net(image[i:i + batch_size].to(device), state[i:i + batch_size].to(device)).cpu()
                           for i in range(0, image.shape[0], batch_size)])  # [N, 5]
    r2 = r_squared(predicted, agents)  # [5]
    return {f"r2_{name}": float(v) for name, v in zip(schema.PRIVILEGED_AGENT_FEATURES, r2, strict=True)}


def split_quality(net: AgentPerception, scenes_dir: str | os.PathLike, split: str | None) -> dict[str, float]:
    """`perception_quality` on every scene of one split of a dataset directory (None: every split)."""
    dataset = SceneDataset(scenes_dir, split=split)
    return perception_quality(net, dataset.batch(list(range(len(dataset)))))


def train_perception_checkpoint(scenes_dir: str | os.PathLike, out: str | os.PathLike, *,
                                split: str = "train", eval_splits: Sequence[str] = (), seed: int = 0,
                                device: torch.device | str = "cpu", extra: dict[str, Any] | None = None,
                                **settings: Any) -> tuple[AgentPerception, dict[str, dict[str, float]]]:
    """Train on ``split`` of a dataset directory (``settings``: `train_agent_perception`'s), measure on it
    and on ``eval_splits``, save to ``out`` with the R^2 in its ``extra``; return the network and the R^2."""
    dataset = SceneDataset(scenes_dir, split=split)
    scenes = dataset.batch(list(range(len(dataset))))
    net = train_agent_perception(scenes, seed=seed, device=device, **settings)
    quality = {split: perception_quality(net, scenes)}
    quality.update({name: split_quality(net, scenes_dir, name) for name in eval_splits})
    save_agent_perception(out, net, extra={**(extra or {}), "split": split, "num_scenes": len(dataset),
                                           "seed": seed, "r2": quality})
    return net, quality

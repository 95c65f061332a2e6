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
from typing import Any, NamedTuple

import torch

from explorevla_rl import schema
from explorevla_rl.envs.scene_replay import scene_observation
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scenes.privileged import agent_features
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.training.functional import r_squared
from explorevla_rl.world_model.agent_perception import AgentPerception, AgentPerceptionConfig
from explorevla_rl.world_model.checkpoint import save_agent_perception

__all__ = ["PerceptionInputs", "dataset_perception_inputs", "perception_inputs", "perception_quality",
           "split_quality", "train_agent_perception", "train_perception_checkpoint"]


class PerceptionInputs(NamedTuple):
    """What `AgentPerception` reads and what it should say, for N scenes.

    Shapes: image uint8 [N, T+1, 3, H, W], state [N, S], agents float32 [N, 5]

    Example:
        >>> from explorevla_rl.scenes.scene import stack_scenes
        >>> from explorevla_rl.scenes.synthetic.world import generate_scene
        >>> def labelled(seeds):  # scenes with three past frames, their inputs and logged agents
        ...     return perception_inputs(stack_scenes([generate_scene(seed=s, road_type="merge",
        ...                                                         image_hw=(16, 32), past_frames=3)
        ...                                           for s in seeds]))
        >>> both = PerceptionInputs.cat([labelled([0, 1]), labelled([7])])
        >>> tuple(both.image.shape), tuple(both.agents.shape)
        ((3, 4, 3, 16, 32), (3, 5))
    """

    image: torch.Tensor
    state: torch.Tensor
    agents: torch.Tensor

    @staticmethod
    def cat(parts: Sequence[PerceptionInputs], *, sources: Sequence[str] | None = None) -> PerceptionInputs:
        """The parts' scenes one after the other; a ``ValueError`` naming the source (``sources[i]``, or
        the part's index) whose frames differ from the first part's."""
        if not parts:
            raise ValueError("no perception inputs to join: give at least one scene set")
        want = tuple(parts[0].image.shape[1:])
        for i, part in enumerate(parts):
            if tuple(part.image.shape[1:]) != want:
                name = sources[i] if sources is not None else f"part {i}"
                first = sources[0] if sources is not None else "part 0"
                raise ValueError(f"the scenes of {name} have frames {tuple(part.image.shape[1:])} "
                                 f"([T+1, 3, H, W]), those of {first} {want}: generate every perception "
                                 "training set with the same --image-size and --past-frames")
        return PerceptionInputs(*(torch.cat(list(field)) for field in zip(*parts)))


def perception_inputs(scenes: Scene) -> PerceptionInputs:
    """What `AgentPerception` reads and what it should say, for a scene batch. Shapes: scenes [N]."""
    obs = scene_observation(scenes)
    return PerceptionInputs(obs[schema.IMAGE_KEY], obs[schema.STATE_KEY], agent_features(scenes))


def dataset_perception_inputs(scenes_dir: str | os.PathLike, split: str | None, *,
                              chunk: int = 256) -> PerceptionInputs:
    """`perception_inputs` of every scene of one split of a dataset directory (None: every split), read
    ``chunk`` scenes at a time (only the frames, the ego status and the agent features stay in memory)."""
    dataset = SceneDataset(scenes_dir, split=split)
    if len(dataset) == 0:
        raise ValueError(f"the scene dataset at {scenes_dir} has no scenes in split {split!r}")
    n = len(dataset)
    return PerceptionInputs.cat([perception_inputs(dataset.batch(list(range(i, min(i + chunk, n)))))
                                 for i in range(0, n, chunk)])


def train_agent_perception(scenes: Scene | PerceptionInputs, config: AgentPerceptionConfig | None = None, *,
                           frames: int | None = None, inputs: str | None = None, epochs: int = 15,
                           batch_size: int = 64, learning_rate: float = 1e-3, weight_decay: float = 1e-3,
                           seed: int = 0, device: torch.device | str = "cpu") -> AgentPerception:
    """An `AgentPerception` fitted to the logged agents of ``scenes`` (frozen, in eval mode).

    ``config`` defaults to the frames' own size, the latest ``frames`` of them (None: every frame the
    scenes hold; the more history, the better a closing speed can be read) and ``inputs`` (one of
    `choices.PERCEPTION_INPUTS`; None: the config's default); give either ``config`` or those two. The
    shuffles and the initial weights come from ``seed`` alone (a private generator; the global RNG state
    is restored afterwards).

    Shapes: scenes [N] (the training scenes, or their `PerceptionInputs`)
    """
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"epochs={epochs} and batch_size={batch_size} must both be >= 1")
    if learning_rate <= 0:
        raise ValueError(f"learning_rate={learning_rate} must be > 0")
    image, state, agents = scenes if isinstance(scenes, PerceptionInputs) else perception_inputs(scenes)
    n = image.shape[0]
    if n < 2:
        raise ValueError(f"training the agent perception needs two or more scenes, got {n}")
    if config is None:
        chosen = {"inputs": inputs} if inputs is not None else {}
        config = AgentPerceptionConfig(image_hw=tuple(image.shape[-2:]),
                                       frames=image.shape[1] if frames is None else frames, **chosen)
    elif frames is not None or inputs is not None:
        raise ValueError(f"frames={frames} and inputs={inputs!r} are for the default config; set them in the "
                         f"config given instead (AgentPerceptionConfig.frames={config.frames}, "
                         f"inputs={config.inputs!r})")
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
def perception_quality(net: AgentPerception, scenes: Scene | PerceptionInputs, *,
                       batch_size: int = 256) -> dict[str, float]:
    """R^2 of each predicted agent feature on ``scenes`` (a batch, or its `PerceptionInputs`), under
    ``"r2_<feature name>"``."""
    image, state, agents = scenes if isinstance(scenes, PerceptionInputs) else perception_inputs(scenes)
    device = net.target_mean.device
    predicted = torch.cat([net(image[i:i + batch_size].to(device), state[i:i + batch_size].to(device)).cpu()
                           for i in range(0, image.shape[0], batch_size)])  # [N, 5]
    r2 = r_squared(predicted, agents)  # [5]
    return {f"r2_{name}": float(v) for name, v in zip(schema.PRIVILEGED_AGENT_FEATURES, r2, strict=True)}


def split_quality(net: AgentPerception, scenes_dir: str | os.PathLike, split: str | None) -> dict[str, float]:
    """`perception_quality` on every scene of one split of a dataset directory (None: every split)."""
    return perception_quality(net, dataset_perception_inputs(scenes_dir, split))


def train_perception_checkpoint(scenes_dir: str | os.PathLike, out: str | os.PathLike, *,
                                split: str = "train", extra_scenes: Sequence[str | os.PathLike] = (),
                                eval_splits: Sequence[str] = (), seed: int = 0,
                                device: torch.device | str = "cpu", extra: dict[str, Any] | None = None,
                                **settings: Any) -> tuple[AgentPerception, dict[str, dict[str, float]]]:
    """Train on ``split`` of a dataset directory and on every scene of the ``extra_scenes`` directories
    (more labelled scenes of the same world, generated from other dataset seeds; ``settings``:
    `train_agent_perception`'s), measure on ``split`` and on ``eval_splits`` of ``scenes_dir``, save to
    ``out`` with the R^2 in its ``extra``; return the network and the R^2."""
    own = dataset_perception_inputs(scenes_dir, split)
    sources = [f"{scenes_dir} (split {split})", *(str(d) for d in extra_scenes)]
    inputs = PerceptionInputs.cat([own, *(dataset_perception_inputs(d, None) for d in extra_scenes)],
                                  sources=sources)
    net = train_agent_perception(inputs, seed=seed, device=device, **settings)
    quality = {split: perception_quality(net, own)}
    quality.update({name: split_quality(net, scenes_dir, name) for name in eval_splits})
    save_agent_perception(out, net, extra={**(extra or {}), "split": split, "num_scenes": own.image.shape[0],
                                           "extra_scenes": [str(d) for d in extra_scenes],
                                           "num_training_scenes": inputs.image.shape[0], "seed": seed,
                                           "r2": quality})
    return net, quality

"""Tiny factories for the scene I/O tests: scenes of random values in every field."""

from __future__ import annotations

import torch

from explorevla_rl.scenes.proto import scene_v1
from explorevla_rl.scenes.scene import Scene


def random_scene(
    seed: int,
    *,
    token: str | None = None,
    log_name: str = "log_a",
    num_agents: int = 3,
    num_polygons: int = 4,
    num_vertices: int = 5,
    num_lights: int = 2,
    image_hw=(8, 12),
    timestamp_us: int | None = None,
    split: str = "train",
) -> Scene:
    """A scene whose every tensor holds random values of its dtype (strings and token lists too)."""
    gen = torch.Generator().manual_seed(seed)
    scene = Scene.blank(
        num_agents=num_agents,
        num_polygons=num_polygons,
        num_vertices=num_vertices,
        num_centerline=7,
        num_lights=num_lights,
        num_reference=9,
        image_hw=image_hw,
        token=token or f"tok_{seed}",
    )
    for name, value in list(scene._tensordict.items()):
        if not isinstance(value, torch.Tensor):
            continue
        if value.dtype == torch.bool:
            new = torch.rand(value.shape, generator=gen) > 0.5
        elif value.dtype == torch.uint8:
            new = torch.randint(0, 256, value.shape, generator=gen, dtype=torch.uint8)
        elif value.dtype == torch.int64:
            new = torch.randint(-5, 1 << 40, value.shape, generator=gen)
        else:
            new = torch.randn(value.shape, generator=gen, dtype=value.dtype) * 1e5
        setattr(scene, name, new)
    scene.polygon_num_vertices = torch.randint(3, num_vertices + 1, (num_polygons,), generator=gen)
    scene.light_polygon_index = torch.randint(0, max(num_polygons, 1), (num_lights,), generator=gen)
    scene.format_version = torch.tensor(1)
    scene.timestamp_us = torch.tensor(seed * 500_000 if timestamp_us is None else timestamp_us)
    scene.log_name, scene.source, scene.data_split = log_name, "synthetic", split
    scene.scene_type, scene.command_text = ("straight", "curve")[seed % 2], f"go ünïcode {seed}"
    scene.agent_tokens = [f"agent_{seed}_{i}" for i in range(num_agents)]
    scene.polygon_tokens = [f"lane:{seed}:{i}" for i in range(num_polygons)]
    return scene


def assert_scenes_equal(a: Scene, b: Scene) -> None:
    """Field by field: same dtype, shape and values (bitwise for floats), same strings and token lists."""
    for _, name, _ in scene_v1.STATE_TENSORS + scene_v1.SENSOR_TENSORS:
        value, other = getattr(a, name), getattr(b, name)
        assert isinstance(other, torch.Tensor), name
        assert value.dtype == other.dtype, (name, value.dtype, other.dtype)
        assert value.shape == other.shape, (name, value.shape, other.shape)
        assert torch.equal(value, other), name
    for name in ("token", "log_name", "source", "data_split", "scene_type", "command_text"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("agent_tokens", "polygon_tokens"):
        assert list(getattr(a, name)) == list(getattr(b, name)), name

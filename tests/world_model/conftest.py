"""Tiny factories for the world-model tests."""

import pytest
import torch

from explorevla_rl.scenes.scene import Scene, stack_scenes
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.data import SceneArrays
from explorevla_rl.world_model.model import UnifiedModel


def tiny_config(**overrides) -> ModelConfig:
    values = dict(
        tokenizer=TokenizerConfig(
            image_hw=(16, 32), downsample=8, codebook_size=16, base_channels=8, max_channels=16
        ),
        dim=32,
        num_layers=2,
        num_heads=4,
    )
    values.update(overrides)
    return ModelConfig(**values)


def tiny_inputs(B: int = 2, G: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    image = torch.randint(0, 256, (B, 2, 3, 16, 32), generator=g, dtype=torch.uint8)
    state = torch.randn(B, 8, generator=g)
    command = torch.randint(0, 4, (B,), generator=g)
    traj = torch.randn(B, G, 8, 3, generator=g) * torch.tensor([10.0, 2.0, 0.2])
    return image, state, command, traj


@pytest.fixture
def tiny_model() -> UnifiedModel:
    torch.manual_seed(0)
    return UnifiedModel(tiny_config()).eval()


def tiny_arrays(n: int = 8, seed: int = 0) -> SceneArrays:
    g = torch.Generator().manual_seed(seed)
    scenes = []
    for i in range(n):
        s = Scene.blank(image_hw=(16, 32), token=f"s{i}")
        s.camera_image = torch.randint(0, 256, (2, 3, 16, 32), generator=g, dtype=torch.uint8)
        s.camera_depth_m = torch.rand(2, 16, 32, generator=g) * 30 + 1
        s.future_image = torch.randint(0, 256, (1, 3, 16, 32), generator=g, dtype=torch.uint8)
        s.future_depth_m = torch.rand(1, 16, 32, generator=g) * 30 + 1
        speed = 2.0 + 8.0 * float(torch.rand((), generator=g))
        s.expert_poses = torch.stack(
            [torch.arange(1, 9.0) * speed * 0.5, torch.zeros(8), torch.zeros(8)], -1
        ).double()
        s.ego_velocity_mps = torch.tensor([[speed, 0.0]] * 4, dtype=torch.float64)
        s.command = torch.tensor(i % 4)
        s.scene_type = "straight" if i % 2 == 0 else "curve"
        scenes.append(s)
    return SceneArrays.from_scenes(stack_scenes(scenes))

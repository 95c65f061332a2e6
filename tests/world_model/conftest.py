"""Tiny factories for the world-model tests."""

import pytest
import torch

from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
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

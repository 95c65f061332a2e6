import pytest
import torch
from torch import nn

from explorevla_rl.training.builders import set_min_log_std
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.model import UnifiedModel


def _tiny_model() -> UnifiedModel:
    tokenizer = TokenizerConfig(image_hw=(16, 32), downsample=8, codebook_size=16, base_channels=8,
                                max_channels=16)
    return UnifiedModel(ModelConfig(tokenizer=tokenizer, dim=32, num_layers=2, num_heads=4)).eval()


def test_set_min_log_std_floors_the_plan_std():
    torch.manual_seed(0)
    model = _tiny_model()
    with torch.no_grad():
        model.traj_head[-1].weight[3:] = 0.0
        model.traj_head[-1].bias[3:] = -4.0  # a sharp head: log_std ~ -4 everywhere
    n = 3
    image = torch.zeros(n, model.config.num_frames, 3, 16, 32, dtype=torch.uint8)
    state, command = torch.zeros(n, model.config.state_dim), torch.ones(n, dtype=torch.int64)
    with torch.no_grad():
        loc, log_std = model.plan(image, state, command)
        assert float(log_std.min()) < -2.0
        set_min_log_std(model, -2.0)
        loc_floored, log_std_floored = model.plan(image, state, command)
    assert model.config.log_std_min == -2.0
    assert float(log_std_floored.min()) == -2.0
    assert torch.equal(loc_floored, loc)  # the mean is untouched
    assert torch.equal(log_std_floored, log_std.clamp_min(-2.0))


def test_set_min_log_std_errors_name_the_problem():
    with pytest.raises(TypeError, match=r"no config\.log_std_min"):
        set_min_log_std(nn.Linear(2, 2), -2.0)
    model = _tiny_model()
    with pytest.raises(ValueError, match=r"min_log_std=3.0 must be below the model's log_std_max=2.0"):
        set_min_log_std(model, 3.0)

import math

import pytest
import torch
from vector_quantize_pytorch import LFQ

from explorevla_rl.world_model.config import ModelConfig, Stage1Config, TokenizerConfig
from explorevla_rl.world_model.tokenizer import ImageTokenizer
from explorevla_rl.world_model.tokenizer_training import fit_tokenizer, reconstruction_metrics


def _tok():
    return ImageTokenizer(
        TokenizerConfig(image_hw=(16, 32), downsample=8, codebook_size=16, base_channels=8, max_channels=16)
    ).eval()


def test_codes_are_lfq_sign_bits_msb_first():
    tok = _tok()
    assert isinstance(tok.rgb.quantizer, LFQ)
    x = tok.rgb_to_unit(torch.randint(0, 256, (2, 3, 16, 32), dtype=torch.uint8))
    z = tok.rgb.encoder(x)  # [2, 4, 2, 4]
    bits = (z > 0).long()
    expected = (bits * torch.tensor([8, 4, 2, 1])[None, :, None, None]).sum(1).flatten(1)
    assert torch.equal(tok.rgb.encode(x), expected)


def test_decode_inverts_shapes_and_errors():
    tok = _tok()
    codes = tok.encode_depth(torch.full((3, 16, 32), 7.0))
    assert codes.shape == (3, 8)
    assert tok.decode_depth(codes).shape == (3, 16, 32)
    with pytest.raises(ValueError, match="decode expects 8 indices"):
        tok.decode_rgb(codes[:, :5])
    with pytest.raises(ValueError, match="tokenizer was built for"):
        tok.encode_rgb(torch.zeros(1, 3, 8, 8, dtype=torch.uint8))


def test_training_reduces_reconstruction_error():
    g = torch.Generator().manual_seed(0)
    images = (torch.rand(32, 3, 1, 1, generator=g) * 255).to(torch.uint8).expand(32, 3, 16, 32).contiguous()
    depth = (torch.rand(32, 1, 1, generator=g) * 30 + 2).expand(32, 16, 32).contiguous()
    tok0 = ImageTokenizer(_tok().config)
    before = reconstruction_metrics(tok0.eval(), images, depth)
    tok, history = fit_tokenizer(
        images, depth, _tok().config, steps=40, batch_size=8, lr=3e-3, progress=False, tokenizer=tok0.train()
    )
    after = reconstruction_metrics(tok, images, depth)
    assert after["psnr_rgb_db"] > before["psnr_rgb_db"] + 1.0
    assert after["absrel_depth"] < before["absrel_depth"]
    assert history[-1]["l1_rgb"] < history[0]["l1_rgb"]


def test_config_validation():
    with pytest.raises(ValueError, match="divisible by downsample"):
        TokenizerConfig(image_hw=(20, 32), downsample=8)
    with pytest.raises(ValueError, match="divisible by num_heads"):
        ModelConfig(dim=30, num_heads=4)
    with pytest.raises(ValueError, match="attn_implementation"):
        ModelConfig(attn_implementation="flash")
    with pytest.raises(ValueError, match="batch_size must be > 0"):
        Stage1Config(scenes="a", out="b", batch_size=0)
    cfg = Stage1Config.paper(scenes="a", out="b")
    from explorevla_rl import defaults

    assert cfg.lr == defaults.STAGE1_LR and cfg.model.tokenizer.codebook_size == defaults.CODEBOOK_SIZE_REAL
    assert ModelConfig(**ModelConfig().to_dict()) == ModelConfig()


@pytest.mark.parametrize(
    ("build", "name"),
    [
        (lambda v: Stage1Config(scenes="a", out="b", lr=v), "Stage1Config.lr"),
        (lambda v: Stage1Config(scenes="a", out="b", weight_decay=v), "Stage1Config.weight_decay"),
        (lambda v: Stage1Config(scenes="a", out="b", grad_clip=v), "Stage1Config.grad_clip"),
        (lambda v: Stage1Config(scenes="a", out="b", traj_loss_weight=v), "Stage1Config.traj_loss_weight"),
        (lambda v: Stage1Config(scenes="a", out="b", counterfactual_max_angle_rad=v),
         "Stage1Config.counterfactual_max_angle_rad"),
        (lambda v: Stage1Config(scenes="a", out="b", counterfactual_speed_range=(0.5, v)),
         r"Stage1Config.counterfactual_speed_range \(high\)"),
        (lambda v: ModelConfig(pose_scale=(v, 5.0, 0.5)), r"ModelConfig.pose_scale \(x\)"),
        (lambda v: ModelConfig(log_std_min=-v), "ModelConfig.log_std_min"),
        (lambda v: ModelConfig(mlp_ratio=v), "ModelConfig.mlp_ratio"),
        (lambda v: TokenizerConfig(depth_max_m=v), "TokenizerConfig.depth_max_m"),
        (lambda v: TokenizerConfig(entropy_loss_weight=v), "TokenizerConfig.entropy_loss_weight"),
    ],
)
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_every_float_setting_refuses_nan_and_inf_by_name(build, name, value):
    with pytest.raises(ValueError, match=rf"^{name} must .*\(a finite number\), got -?{value!r}"):
        build(value)

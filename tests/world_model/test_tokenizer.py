import math

import pytest
import torch
from vector_quantize_pytorch import LFQ

from explorevla_rl.training.tokenizer_training import fit_tokenizer, reconstruction_metrics
from explorevla_rl.world_model.config import ModelConfig, Stage1Config, TokenizerConfig
from explorevla_rl.world_model.tokenizer import ChannelNorm, ImageTokenizer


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


def test_space_to_depth_and_residual_blocks_keep_the_token_grid():
    cfg = TokenizerConfig(image_hw=(16, 32), downsample=8, codebook_size=16, base_channels=8, max_channels=16,
                          space_to_depth=2)
    assert cfg.num_stages == 2  # 2 x 2 blocks, then two stride-2 stages: 8 x 8 patches
    tok = ImageTokenizer(cfg).eval()
    assert isinstance(tok.rgb.encoder[0], torch.nn.PixelUnshuffle)
    assert isinstance(tok.rgb.decoder[-1], torch.nn.PixelShuffle)
    codes = tok.encode_rgb(torch.randint(0, 256, (3, 3, 16, 32), dtype=torch.uint8))
    assert codes.shape == (3, 8) and tok.decode_rgb(codes).shape == (3, 3, 16, 32)
    with pytest.raises(ValueError, match="space_to_depth must be a power of two below downsample"):
        TokenizerConfig(image_hw=(16, 32), downsample=8, space_to_depth=8)


def test_the_default_is_main_s_tokenizer_and_fine_is_the_8x8_residual_preset():
    # a config.json written before the architecture and loss fields existed reads as the default
    old = {"image_hw": [64, 112], "downsample": 16, "codebook_size": 256, "base_channels": 8,
           "max_channels": 64, "depth_min_m": 1.0, "depth_max_m": 100.0, "entropy_loss_weight": 0.1,
           "commitment_loss_weight": 0.25}
    cfg = TokenizerConfig(**old)
    assert cfg == TokenizerConfig() and ModelConfig(tokenizer=old).tokenizer == cfg
    assert (cfg.architecture, cfg.space_to_depth, cfg.l1_weight, cfg.mse_weight) == ("conv", 1, 1.0, 0.0)
    assert cfg.tokens_hw == (4, 7) and cfg.num_stages == 4
    assert not isinstance(ImageTokenizer(cfg).rgb.encoder[0], torch.nn.PixelUnshuffle)
    fine = TokenizerConfig.fine()
    assert fine == TokenizerConfig.preset("fine") and fine.tokens_hw == (8, 14) and fine.codebook_size == 1024
    assert (fine.architecture, fine.space_to_depth, fine.num_stages) == ("residual", 2, 2)
    assert TokenizerConfig.fine(image_hw=(16, 32)).tokens_hw == (2, 4)
    with pytest.raises(ValueError, match=r"unknown tokenizer preset 'coarse': expected one of \['default'"):
        TokenizerConfig.preset("coarse")


def test_the_cli_lists_the_tokenizer_presets_of_the_config():
    from explorevla_rl.world_model.commands import TOKENIZER_PRESET_NAMES
    from explorevla_rl.world_model.config import TOKENIZER_PRESETS

    assert sorted(TOKENIZER_PRESET_NAMES) == sorted(TOKENIZER_PRESETS)


def test_loss_weights_pick_l1_or_squared_error():
    images = torch.randint(0, 256, (2, 3, 16, 32), dtype=torch.uint8)
    depth = torch.rand(2, 16, 32) * 20 + 1
    base = dict(image_hw=(16, 32), downsample=8, codebook_size=16, base_channels=8, max_channels=16)
    torch.manual_seed(0)
    mse = ImageTokenizer(TokenizerConfig(**base, l1_weight=0.0, mse_weight=10.0)).eval().loss(images, depth)
    torch.manual_seed(0)
    l1 = ImageTokenizer(TokenizerConfig(**base, l1_weight=1.0, mse_weight=0.0)).eval().loss(images, depth)
    torch.testing.assert_close(mse["mse_rgb"], l1["mse_rgb"])  # the same weights: the same errors
    torch.testing.assert_close(mse["loss"] - mse["lfq_aux"], 10 * (mse["mse_rgb"] + mse["mse_depth"]))
    torch.testing.assert_close(l1["loss"] - l1["lfq_aux"], l1["l1_rgb"] + l1["l1_depth"])
    with pytest.raises(ValueError, match="l1_weight and mse_weight must not both be 0"):
        TokenizerConfig(**base, l1_weight=0.0, mse_weight=0.0)


def test_edge_weight_weighs_each_pixel_by_the_edges_of_the_true_frame():
    from explorevla_rl.world_model import functional as WF

    base = dict(image_hw=(16, 32), downsample=8, codebook_size=16, base_channels=8, max_channels=16,
                l1_weight=0.0, mse_weight=10.0)
    g = torch.Generator().manual_seed(3)
    images = torch.randint(0, 256, (2, 3, 16, 32), generator=g, dtype=torch.uint8)
    depth = torch.rand(2, 16, 32, generator=torch.Generator().manual_seed(4)) * 20 + 1
    torch.manual_seed(0)
    tok = ImageTokenizer(TokenizerConfig(**base, edge_weight=3.0)).eval()
    out = tok.loss(images, depth)
    x_rgb, x_depth = tok.rgb_to_unit(images), tok.depth_to_unit(depth)
    err_rgb, err_depth = tok.rgb(x_rgb)[0] - x_rgb, tok.depth(x_depth)[0] - x_depth
    expected = 10 * (((1 + 3 * WF.edge_map(x_rgb)) * err_rgb.square()).mean()
                     + ((1 + 3 * WF.edge_map(x_depth)) * err_depth.square()).mean())
    torch.testing.assert_close(out["loss"] - out["lfq_aux"], expected)
    assert float(out["loss"] - out["lfq_aux"]) > float(10 * (out["mse_rgb"] + out["mse_depth"]))
    flat = torch.full((2, 3, 16, 32), 90, dtype=torch.uint8), torch.full((2, 16, 32), 7.0)
    torch.manual_seed(0)
    plain = ImageTokenizer(TokenizerConfig(**base)).eval().loss(*flat)
    torch.testing.assert_close(tok.loss(*flat)["loss"], plain["loss"])  # no edges: no extra weight
    with pytest.raises(ValueError, match="edge_weight"):
        TokenizerConfig(**base, edge_weight=-1.0)


def test_a_patchs_code_depends_on_its_neighbourhood_only():
    torch.manual_seed(0)
    base = dict(image_hw=(16, 128), downsample=8, codebook_size=16, base_channels=8, max_channels=16)
    g = torch.Generator().manual_seed(1)
    left = torch.randint(0, 256, (1, 3, 16, 64), generator=g, dtype=torch.uint8)
    a = torch.cat([left, torch.zeros(1, 3, 16, 64, dtype=torch.uint8)], -1)
    b = torch.cat([left, torch.full((1, 3, 16, 64), 255, dtype=torch.uint8)], -1)  # far away: other pixels
    local = ImageTokenizer(TokenizerConfig(**base, architecture="residual")).eval()  # channel norm: per pixel
    codes_a, codes_b = local.encode_rgb(a), local.encode_rgb(b)
    assert torch.equal(codes_a[:, :2], codes_b[:, :2]) and not torch.equal(codes_a, codes_b)
    # GroupNorm (the "conv" architecture) normalizes by the whole frame: the far half moves the latents
    glob = ImageTokenizer(TokenizerConfig(**base, architecture="conv", space_to_depth=1)).eval()
    z_a, z_b = glob.rgb.encoder(glob.rgb_to_unit(a)), glob.rgb.encoder(glob.rgb_to_unit(b))
    assert not torch.allclose(z_a[..., :2], z_b[..., :2], atol=1e-3)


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


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_channel_norm_is_a_per_pixel_layer_norm_in_either_memory_layout(layout):
    torch.manual_seed(0)
    norm = ChannelNorm(6)
    with torch.no_grad():
        norm.weight.copy_(torch.randn(1, 6, 1, 1))
        norm.bias.copy_(torch.randn(1, 6, 1, 1))
    x = (torch.randn(2, 6, 3, 5) * 4 + 2).contiguous(memory_format=layout)
    mean, var = x.mean(1, keepdim=True), x.var(1, keepdim=True, unbiased=False)
    expected = (x - mean) / torch.sqrt(var + norm.eps) * norm.weight + norm.bias
    assert torch.allclose(norm(x), expected, atol=1e-5)


def test_codes_and_images_come_back_contiguous_whatever_the_input_layout():
    tok = _tok()
    image = torch.randint(0, 256, (3, 3, 16, 32), dtype=torch.uint8)
    codes = tok.encode_rgb(image)
    assert torch.equal(tok.encode_rgb(image.contiguous(memory_format=torch.channels_last)), codes)
    assert codes.is_contiguous()
    assert tok.decode_rgb(codes).is_contiguous() and tok.decode_depth(codes).is_contiguous()


def test_encode_and_decode_in_chunks_give_what_one_batch_gives(monkeypatch):
    from explorevla_rl.world_model import tokenizer as T

    tok = _tok()
    image = torch.randint(0, 256, (5, 3, 16, 32), dtype=torch.uint8)
    codes, rgb = tok.encode_rgb(image), tok.decode_rgb(tok.encode_rgb(image))
    assert tok.rgb.frames_per_chunk >= 5  # a tiny frame: one chunk
    frame_bytes = 8 * 16 * 32 * 4  # base_channels x H x W float32 (no space-to-depth)
    monkeypatch.setattr(T, "ALLOCATION_CHUNK_BYTES", 2 * frame_bytes)
    assert tok.rgb.frames_per_chunk == 2
    assert torch.equal(tok.encode_rgb(image), codes)
    assert torch.allclose(tok.decode_rgb(codes), rgb, atol=1e-6)


@pytest.mark.parametrize("architecture", ["conv", "residual"])
def test_the_training_pass_and_encode_give_the_same_codes(architecture):
    torch.manual_seed(0)
    tok = ImageTokenizer(TokenizerConfig(image_hw=(16, 32), downsample=8, codebook_size=16, base_channels=8,
                                         max_channels=16, architecture=architecture)).eval()
    image = torch.randint(0, 256, (6, 3, 16, 32), dtype=torch.uint8)
    with torch.no_grad():
        recon, indices, _ = tok.rgb(tok.rgb_to_unit(image))  # NCHW, as training runs
        assert torch.equal(indices, tok.encode_rgb(image))  # channels-last, in chunks
        assert torch.allclose(recon, tok.rgb.decode(indices), atol=1e-5)

import json
import math

import pytest
import torch

from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scenes.synthetic.render import render_frames
from explorevla_rl.scenes.synthetic.world import generate_scene
from explorevla_rl.world_model.config import TokenizerConfig
from explorevla_rl.world_model.data import SceneArrays
from explorevla_rl.world_model.evaluation import (
    COUNTERFACTUALS,
    agent_masks,
    counterfactual_set,
    evaluate_world_model,
    render_backgrounds,
    tokenizer_metrics,
)
from explorevla_rl.world_model.model import UnifiedModel

from .conftest import tiny_config

HW = (16, 32)


class _Stub(torch.nn.Module):
    """A "tokenizer" whose codes are the pixels; ``decode`` returns them or a fixed image."""

    def __init__(self, rgb_out=None, depth_out=None):
        super().__init__()
        self.config = TokenizerConfig(image_hw=HW, downsample=8, codebook_size=16)
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.rgb_out, self.depth_out = rgb_out, depth_out

    def encode_rgb(self, image):
        return image.long()

    def decode_rgb(self, codes):
        return codes.float() / 255.0 if self.rgb_out is None else self.rgb_out

    def encode_depth(self, depth_m):
        return depth_m

    def decode_depth(self, codes):
        return codes if self.depth_out is None else self.depth_out


@pytest.fixture(scope="module")
def scenes():
    cases = ((1, "straight"), (4, "intersection"))
    return [generate_scene(seed=s, road_type=t, image_hw=HW) for s, t in cases]


def test_agent_masks_are_the_pixels_nearer_than_the_agent_free_render(scenes):
    rgb, depth = render_frames(scenes[0], image_hw=HW)
    bg_rgb, bg_depth = render_backgrounds(scenes)
    assert torch.equal(rgb[:2], scenes[0].camera_image) and torch.equal(rgb[2], scenes[0].future_image[0])
    mask = agent_masks(depth, bg_depth[0])  # [3, H, W]
    assert mask.any(), "the test scene should show an agent"
    # outside the agents the two renders are the same picture; inside, the colours differ
    assert torch.equal(rgb.permute(1, 0, 2, 3)[:, ~mask], bg_rgb[0].permute(1, 0, 2, 3)[:, ~mask])
    assert (bg_depth[0][mask] > depth[mask]).all()


def test_tokenizer_metrics_perfect_and_vanished(scenes):
    arrays = SceneArrays.from_scenes(stack_scenes(scenes))
    rgb = torch.cat([arrays.image, arrays.future_image[:, None]], 1).flatten(0, 1)
    depth = torch.cat([arrays.depth_m, arrays.future_depth_m[:, None]], 1).flatten(0, 1)
    bg_rgb, bg_depth = (x.flatten(0, 1) for x in render_backgrounds(scenes))
    perfect = tokenizer_metrics(_Stub(), rgb, depth, bg_rgb, bg_depth, chunk=4)
    assert perfect["agent_error_ratio"] == 0.0 and perfect["depth_absrel"] == 0.0
    assert perfect["rgb_psnr_db"] == pytest.approx(100.0) and perfect["num_frames"] == 6
    stub = _Stub(bg_rgb.float() / 255.0, bg_depth)  # decodes every frame to its agent-free render
    vanished = tokenizer_metrics(stub, rgb, depth, bg_rgb, bg_depth, chunk=len(rgb))
    assert vanished["agent_error_ratio"] == pytest.approx(1.0)
    assert vanished["depth_agent_error_ratio"] == pytest.approx(1.0)


def test_counterfactual_set_order_and_values():
    expert = torch.stack([torch.arange(1, 9.0) * 2, torch.zeros(8), torch.zeros(8)], -1)[None]  # 4 m/s
    cf = counterfactual_set(expert)
    assert cf.shape == (1, len(COUNTERFACTUALS), 8, 3)
    names = [name for name, _, _ in COUNTERFACTUALS]
    left, right = cf[0, names.index("shift_left")], cf[0, names.index("shift_right")]
    assert torch.allclose(left[:, 1], torch.full((8,), 1.5))
    assert torch.allclose(right[:, 1], torch.full((8,), -1.5))
    assert torch.allclose(cf[0, names.index("slower"), :, 0], expert[0, :, 0] * 0.5)
    assert torch.allclose(cf[0, names.index("faster"), :, 0], expert[0, :, 0] * 1.5)


def test_evaluate_world_model_keys_and_ranges(scenes):
    torch.manual_seed(0)
    model = UnifiedModel(tiny_config()).eval()
    arrays = SceneArrays.from_scenes(stack_scenes(scenes))
    out = evaluate_world_model(model, arrays, scenes, steps=2, chunk=1)
    assert sorted(out["tokenizer"]) == ["agent_error_ratio", "depth_absrel", "rgb_psnr_db"]
    assert sorted(out["future"]) == [
        "action_sensitivity", "agent_error_ratio", "copy_last_rgb_psnr_db", "rgb_psnr_db"
    ]
    assert out["num_scenes"] == 2
    assert 0.0 <= out["future"]["action_sensitivity"] <= 1.0
    assert out["details"]["pairs"] == 2 * len(COUNTERFACTUALS)
    mse = [(s.camera_image[-1].float() - s.future_image[0].float()).div(255).square().mean() for s in scenes]
    copy_last = torch.stack([10 * torch.log10(1 / m) for m in mse]).mean()
    assert math.isclose(out["future"]["copy_last_rgb_psnr_db"], float(copy_last), rel_tol=1e-5)
    json.dumps(out)  # plain numbers only
    with pytest.raises(ValueError, match="got 1 scenes for 2 rows"):
        evaluate_world_model(model, arrays, scenes[:1])

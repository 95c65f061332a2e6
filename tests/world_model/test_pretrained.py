"""The shipped fine tokenizer: it loads, it is the fine preset, it keeps the agents of new synthetic scenes,
and stage 1 starts from it unless told to train one."""

import pytest
import torch

from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scenes.synthetic.generate import generate_scenes, plan_dataset
from explorevla_rl.training.stage1 import train_stage1
from explorevla_rl.world_model.checkpoint import load_checkpoint, load_tokenizer, read_extra
from explorevla_rl.world_model.config import ModelConfig, Stage1Config, TokenizerConfig
from explorevla_rl.world_model.data import SceneArrays
from explorevla_rl.world_model.evaluation import render_backgrounds, tokenizer_metrics
from explorevla_rl.world_model.pretrained import PRETRAINED_TOKENIZERS, pretrained_tokenizer_dir

MAX_SHIPPED_BYTES = 20 * 1024 * 1024


@pytest.fixture(scope="module")
def scenes():
    """Six synthetic scenes of a dataset seed the tokenizer never saw (it was trained on seed 101)."""
    return generate_scenes(plan_dataset(num_scenes=6, seed=3, test_fraction=0.0))


def test_the_shipped_tokenizer_is_the_fine_preset_and_small():
    path = pretrained_tokenizer_dir(TokenizerConfig.fine())
    assert path == PRETRAINED_TOKENIZERS["fine"]
    assert (path / "model.safetensors").stat().st_size < MAX_SHIPPED_BYTES
    assert load_tokenizer(path).config == TokenizerConfig.fine()
    assert read_extra(path)["command"].startswith("explorevla-rl scenes generate")  # how to make it again
    assert pretrained_tokenizer_dir(TokenizerConfig.fine(codebook_size=4096)) is None


def test_the_shipped_tokenizer_keeps_frames_and_agents_of_unseen_scenes(scenes):
    tok = load_tokenizer(PRETRAINED_TOKENIZERS["fine"])
    rgb = torch.stack([s.camera_image for s in scenes]).flatten(0, 1)  # [6 * 2, 3, 64, 112]
    depth = torch.stack([s.camera_depth_m for s in scenes]).flatten(0, 1)
    bg_rgb, bg_depth = render_backgrounds(scenes)  # [6, 3 frames, ...]: past, current, future
    m = tokenizer_metrics(tok, rgb, depth, bg_rgb[:, :2].flatten(0, 1), bg_depth[:, :2].flatten(0, 1))
    # measured on 300 frames of another unseen dataset: 30.0 dB, agent error ratio 0.22, AbsRel 0.026
    assert m["rgb_psnr_db"] > 27.0
    assert m["agent_error_ratio"] < 0.4  # 1.0 would mean the agents vanished
    assert m["depth_absrel"] < 0.06


@pytest.mark.filterwarnings("ignore:calibration gave high bound")  # a 2-step model is not calibratable
def test_stage1_starts_from_the_shipped_tokenizer_unless_told_to_train_one(scenes, tmp_path):
    arrays = SceneArrays.from_scenes(stack_scenes(scenes))
    model = ModelConfig(tokenizer=TokenizerConfig.fine(), dim=16, num_layers=1, num_heads=2)
    common = dict(scenes=tmp_path / "unused", model=model, pretrain_steps=1, sft_steps=1, batch_size=2,
                  tokenizer_steps=1, tokenizer_batch_size=2, calibration_scenes=2, progress=False)
    out = train_stage1(Stage1Config(out=tmp_path / "shipped", **common), train_arrays=arrays,
                       test_arrays=arrays)
    assert read_extra(out)["tokenizer_source"] == "pretrained" and not (out / "tokenizer").exists()
    shipped = load_tokenizer(PRETRAINED_TOKENIZERS["fine"]).state_dict()
    used = load_checkpoint(out)[0].tokenizer.state_dict()
    assert all(torch.equal(used[k], v) for k, v in shipped.items())
    trained = train_stage1(Stage1Config(out=tmp_path / "trained", pretrained_tokenizer=False, **common),
                           train_arrays=arrays, test_arrays=arrays)
    assert read_extra(trained)["tokenizer_source"] == "trained" and (trained / "tokenizer").is_dir()


def test_the_shipped_perception_reads_the_agents_ahead_of_scenes_it_never_saw():
    from explorevla_rl.training.perception import perception_inputs, perception_quality
    from explorevla_rl.world_model.checkpoint import load_agent_perception
    from explorevla_rl.world_model.pretrained import (
        PRETRAINED_PERCEPTION,
        REPRODUCE,
        pretrained_perception_dir,
    )

    path = pretrained_perception_dir((64, 112), frames=4)
    assert path == PRETRAINED_PERCEPTION and pretrained_perception_dir((64, 112), frames=2) is None
    assert pretrained_perception_dir((256, 448), frames=4) is None
    net = load_agent_perception(path)
    assert (net.config.frames, net.config.inputs) == (4, "differences")
    assert "train-perception" in REPRODUCE["agent_perception"]
    # 48 scenes of a dataset seed it was not trained on (it learnt from seeds 0 and 101), four frames each
    plans = plan_dataset(num_scenes=48, seed=5, test_fraction=0.0)
    fresh = stack_scenes(generate_scenes(plans, past_frames=3))
    quality = perception_quality(net, fresh)
    assert quality["r2_agent_0_distance_m"] > 0.6  # val2's 960 scenes: 0.91
    with pytest.raises(ValueError, match=r"T\+1 >= 4"):  # two frames are not enough for it
        net(perception_inputs(fresh).image[:, -2:], perception_inputs(fresh).state)

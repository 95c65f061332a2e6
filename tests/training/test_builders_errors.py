"""Configuration errors fail before any work starts and name the value to change."""

from __future__ import annotations

import shutil

import pytest
import torch

from explorevla_rl.training import builders, checkpoint
from explorevla_rl.training.checkpoint import save_training_state
from explorevla_rl.training.grpo import train_grpo
from explorevla_rl.world_model.checkpoint import save_checkpoint
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.model import UnifiedModel

from .test_workers import IMAGE_HW, make_run, run_config

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def run_files(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("errors"))


def _stage1_of_width(path, dim):
    tokenizer = TokenizerConfig(image_hw=IMAGE_HW, downsample=8, codebook_size=16, base_channels=8,
                                max_channels=16)
    return save_checkpoint(path, UnifiedModel(ModelConfig(tokenizer=tokenizer, dim=dim, num_layers=1,
                                                          num_heads=2)))


def _grpo_checkpoint(config):
    """A GRPO checkpoint of ``config``'s model at ``config.checkpoint_path`` (as a run writes it)."""
    model, _ = builders.build_model(config.replace(resume=False), CPU)
    return save_training_state(config.checkpoint_path, model=model, position={"step": 1},
                               config=config.to_dict())


def test_a_lora_target_that_matches_nothing_fails_before_the_scenes_are_opened(run_files, tmp_path):
    config = run_config(tmp_path, tmp_path / "missing_scenes", run_files[1],
                        lora_target_modules=("no_such_proj",))
    match = r"lora_target_modules=\('no_such_proj',\): LoRA target 'no_such_proj' matches no module"
    with pytest.raises(ValueError, match=match):
        train_grpo(config)  # the missing scenes directory would be the next error
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_resuming_with_a_stage1_model_of_another_size_names_the_fields(run_files, tmp_path):
    scenes, _ = run_files
    stage1 = _stage1_of_width(tmp_path / "stage1", 16)
    config = run_config(tmp_path, scenes, stage1, resume=True)
    path = _grpo_checkpoint(config)
    builders.build_model(config, CPU)  # the same model: fine
    shutil.rmtree(stage1)
    _stage1_of_width(stage1, 32)  # the stage-1 directory now holds a wider model
    with pytest.raises(ValueError, match=r"was written for another model: dim 16 vs 32 \(checkpoint vs this "
                                         r"model\); set stage1_checkpoint"):
        builders.build_model(config, CPU)
    with pytest.raises(ValueError, match=r"GRPO checkpoint .*last.pt \(stage1_checkpoint .*\) was written "
                                         r"for another model: dim 16 vs 32"):
        builders.load_policy_model(path)


def test_resuming_with_other_lora_settings_names_the_parameter_shapes(run_files, tmp_path):
    config = run_config(tmp_path, *run_files, resume=True)
    _grpo_checkpoint(config)
    with pytest.raises(ValueError, match=r"does not fit this model: .*other shapes \(checkpoint vs model\) "
                                         r"\[.*lora_A.* \(2, 16\) vs \(4, 16\)"):
        builders.build_model(config.replace(lora_rank=4), CPU)


def test_resuming_with_the_other_policy_names_it(run_files, tmp_path):
    lora = run_config(tmp_path, *run_files, resume=True)
    _grpo_checkpoint(lora)
    residual = lora.replace(policy="residual", noise_settings={"explore_direction": False})
    match = r"was trained with policy='lora', this run builds policy='residual'; resume with --policy lora"
    with pytest.raises(ValueError, match=match):
        builders.build_model(residual, CPU)
    assert builders.build_model(residual.replace(resume=False), CPU)  # a new run is fine


def test_resuming_a_residual_head_with_another_noise_model_names_both(run_files, tmp_path):
    residual = run_config(tmp_path, *run_files, resume=True, policy="residual",
                          noise_settings={"explore_direction": False})
    _grpo_checkpoint(residual)
    smoothing = residual.replace(noise_settings={"explore_direction": False, "smoothing_std": 0.5})
    match = (r"was trained with the noise model KinematicNoise\(.*smoothing_std=0.0.*\), this run builds "
             r"KinematicNoise\(.*smoothing_std=0.5.*\); the residual head outputs that model's coefficients")
    with pytest.raises(ValueError, match=match):
        builders.build_model(smoothing, CPU)
    assert builders.build_model(residual, CPU)  # the same noise: fine


def test_a_residual_head_saved_in_raw_coefficient_units_is_refused(run_files, tmp_path):
    residual = run_config(tmp_path, *run_files, resume=True, policy="residual")
    path = _grpo_checkpoint(residual)
    payload = torch.load(path, weights_only=True)
    payload["format_version"] = 1  # written before the head spoke in exploration stds
    payload["content_sha256"] = checkpoint.content_hash(payload)
    torch.save(payload, path)
    match = r"format version 1\) holds a residual head that outputs raw noise coefficients.*Retrain it"
    with pytest.raises(ValueError, match=match):
        builders.build_model(residual, CPU)
    with pytest.raises(ValueError, match=match):
        builders.load_policy_model(path)


def test_a_missing_train_split_names_the_field_and_the_splits(run_files, tmp_path):
    config = run_config(tmp_path, *run_files, train_split="val")
    with pytest.raises(ValueError, match=r"train_split='val': the scene dataset at .* has no such split, "
                                         r"only \['test', 'train'\]; set train_split \(--train-split\)"):
        builders.build_env(config, None, None, CPU)


def test_scenes_of_another_image_size_than_the_model_fail_before_collecting(run_files, tmp_path):
    from explorevla_rl.scenes.synthetic.generate import generate_dataset

    wide = generate_dataset(tmp_path / "wide", num_scenes=3, seed=1, test_fraction=0.34, image_hw=(16, 48))
    config = run_config(tmp_path, wide, run_files[1])
    model, normalizer = builders.build_model(config, CPU)
    env = builders.build_env(config, None, builders.build_reward(config, model, normalizer), CPU)
    with pytest.raises(ValueError, match=r"camera frames are 2 x 16x48 but the stage-1 model reads the "
                                         r"latest 2 of 16x32 \(num_frames x tokenizer.image_hw\)"):
        builders.build_collector(config, env, builders.build_actor(model), num_steps=1)


def test_scenes_with_fewer_frames_than_the_model_reads_fail_and_more_are_fine(run_files, tmp_path):
    from explorevla_rl.scenes.synthetic.generate import generate_dataset

    for past_frames in (0, 3):
        scenes = generate_dataset(tmp_path / f"p{past_frames}", num_scenes=3, seed=1, test_fraction=0.34,
                                  image_hw=(16, 32), past_frames=past_frames)
        config = run_config(tmp_path, scenes, run_files[1])
        model, normalizer = builders.build_model(config, CPU)
        env = builders.build_env(config, None, builders.build_reward(config, model, normalizer), CPU)
        if past_frames == 0:
            with pytest.raises(ValueError, match=r"camera frames are 1 x 16x32 .* at least 1 past frames"):
                builders.build_collector(config, env, builders.build_actor(model), num_steps=1)
        else:
            builders.build_collector(config, env, builders.build_actor(model), num_steps=1)

import argparse

import pytest

from explorevla_rl import defaults
from explorevla_rl.cli import build_parser
from explorevla_rl.training.commands import config_from_args


def _parse(*argv):
    return build_parser().parse_args(["grpo", *argv])


def test_every_config_field_is_a_flag_and_presets_fill_the_rest():
    args = _parse("--group-size", "4", "--batch-size", "16", "--minibatch-size", "8", "--no-train-head",
                  "--lora-target-modules", "q_proj", "v_proj", "--clip-epsilon-high", "0.28",
                  "--eval-max-scenes", "5")
    config = config_from_args(args)
    assert (config.group_size, config.batch_size, config.minibatch_size) == (4, 16, 8)
    assert config.train_head is False and config.lora_target_modules == ("q_proj", "v_proj")
    assert config.clip_epsilon_high == 0.28 and config.eval_max_scenes == 5
    assert config.learning_rate == defaults.STAGE2_LR  # the paper preset by default
    assert config_from_args(_parse("--preset", "small_cpu")).lora_rank == 8


def test_bad_values_surface_the_config_error():
    with pytest.raises(ValueError, match="batch_size=30 is not a multiple of group_size=8"):
        config_from_args(_parse("--batch-size", "30"))
    with pytest.raises(SystemExit):
        _parse("--steps", "many")


def test_eval_command_flags():
    args = build_parser().parse_args(["eval", "--scenes", "d", "--checkpoint", "c.pt", "--version", "v2",
                                      "--best-of-n", "--out", "o"])
    assert (args.version, args.best_of_n, args.split, args.out) == ("v2", defaults.BEST_OF_N, "test", "o")
    assert isinstance(args.func, type(lambda: None)) and isinstance(args, argparse.Namespace)


def test_collector_worker_flags():
    config = config_from_args(_parse("--preset", "small_cpu", "--collector-workers", "2",
                                     "--collector-backend", "ray"))
    assert (config.collector_workers, config.collector_backend) == (2, "ray")
    assert config_from_args(_parse()).collector_workers == 0  # in-process by default
    with pytest.raises(ValueError, match=r"collector_workers=3 does not divide the 4 scenes of a collection"):
        config_from_args(_parse("--collector-workers", "3"))


def test_reward_flags_take_names_weights_and_list_the_installed_terms(installed_plugin):
    from explorevla_rl.training.builders import build_reward

    help_text = build_parser()._subparsers._group_actions[0].choices["grpo"].format_help()
    assert "lane_centering" in help_text and "--reward-term NAME[:WEIGHT]" in help_text
    config = config_from_args(_parse("--reward", "lane_centering"))
    assert (config.reward, config.reward_terms) == ("lane_centering", ())
    config = config_from_args(_parse("--reward-term", "pdm", "--reward-term", "lane_centering:0.1"))
    assert (config.reward, config.reward_terms) == (None, ("pdm", "lane_centering:0.1"))  # the terms alone
    reward = build_reward(config, model=None, normalizer=None)  # no bonus: no world model needed
    assert reward.names == ["pdms", "lane_centering"] and reward.weights == [1.0, 0.1]
    config = config_from_args(_parse("--reward", "pdms", "--reward-term", "lane_centering:0.5"))
    assert build_reward(config, model=None, normalizer=None).weights == [1.0, 0.5]


def test_an_unknown_reward_lists_the_known_names(capsys):
    from explorevla_rl.cli import main

    assert main(["grpo", "--reward", "lane_keeping"]) == 2
    err = capsys.readouterr().err
    assert "no reward term named 'lane_keeping': known names are" in err and "'safety_gated'" in err


def test_grpo_trains_a_plugin_reward_chosen_on_the_command_line(installed_plugin, tmp_path, capsys):
    import json

    import torch

    from explorevla_rl.cli import main
    from explorevla_rl.scenes.synthetic import generate_dataset
    from explorevla_rl.world_model.checkpoint import save_checkpoint
    from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    from explorevla_rl.world_model.model import UnifiedModel

    scenes = generate_dataset(tmp_path / "scenes", num_scenes=6, seed=0, test_fraction=0.34,
                              image_hw=(16, 16), progress=False)
    torch.manual_seed(0)
    model = UnifiedModel(ModelConfig(tokenizer=TokenizerConfig(image_hw=(16, 16), codebook_size=16), dim=16,
                                     num_layers=1, num_heads=2))
    save_checkpoint(tmp_path / "stage1", model)
    argv = ["grpo", "--preset", "small_cpu", "--scenes", str(scenes), "--stage1-checkpoint",
            str(tmp_path / "stage1"), "--out-dir", str(tmp_path / "run"), "--reward-term", "lane_centering",
            "--reward-term", "pdm:0.5", "--steps", "2", "--group-size", "2", "--batch-size", "4",
            "--minibatch-size", "4", "--lora-rank", "2", "--lora-alpha", "4", "--no-progress",
            "--device", "cpu", "--logger", "none"]
    assert main(argv) == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    last = summary["history"][-1]
    assert summary["steps"] == 2 and summary["config"]["reward_terms"] == ["lane_centering", "pdm:0.5"]
    assert last["reward/total"] == pytest.approx(last["reward/lane_centering"] + 0.5 * last["reward/pdms"])
    assert "advantage/bonus_share" in last  # PDMS is the quality part
    capsys.readouterr()


def test_noise_flags_choose_the_model_and_its_settings_as_json():
    config = config_from_args(_parse("--preset", "small_cpu", "--noise", "kinematic",
                                     "--noise-settings", '{"speed_std_mps": [0.5, 0.25]}'))
    assert config.noise == "kinematic" and config.noise_settings == {"speed_std_mps": [0.5, 0.25]}
    assert config_from_args(_parse("--preset", "small_cpu", "--noise", "per_pose")).min_log_std == -2.0
    with pytest.raises(SystemExit):
        _parse("--noise-settings", "speed=0.5")
    with pytest.raises(ValueError, match=r"noise_settings \['width'\] are not settings of noise='kinematic'"):
        config_from_args(_parse("--preset", "small_cpu", "--noise-settings", '{"width": 1}'))

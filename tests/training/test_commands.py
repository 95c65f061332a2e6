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

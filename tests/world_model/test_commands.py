import re

import pytest

from explorevla_rl.cli import build_parser


def test_world_model_commands_are_registered():
    parser = build_parser()
    args = parser.parse_args(["train-stage1", "--scenes", "d", "--out", "c", "--preset", "paper", "--resume"])
    assert args.func.__name__ == "_train_stage1" and args.preset == "paper" and args.resume
    args = parser.parse_args(
        ["analyze-bonus", "--scenes", "d", "--checkpoint", "c", "--json", "t.json", "--plot", "p.png"]
    )
    assert str(args.json) == "t.json" and str(args.plot) == "p.png" and args.signal == "entropy"
    args = parser.parse_args(["train-tokenizer", "--scenes", "d", "--out", "t"])
    assert args.steps == 300 and args.func.__name__ == "_train_tokenizer"
    args = parser.parse_args(["sample-futures", "--scenes", "d", "--checkpoint", "c", "--out", "f.png"])
    assert args.rows == 4


def test_stage1_config_from_arguments(tmp_path):
    from explorevla_rl import defaults
    from explorevla_rl.world_model.commands import _stage1_config

    parser = build_parser()
    args = parser.parse_args(
        [
            "train-stage1",
            "--scenes",
            str(tmp_path),
            "--out",
            str(tmp_path / "c"),
            "--sft-steps",
            "7",
            "--counterfactuals",
            "2",
            "--counterfactual-change-weight",
            "4",
        ]
    )
    cfg = _stage1_config(args)
    assert cfg.sft_steps == 7 and cfg.counterfactuals_per_scene == 2 and cfg.lr == 1e-3
    assert cfg.counterfactual_change_weight == 4.0 and cfg.model.future_warp_camera is None
    from explorevla_rl.world_model.warp import SYNTHETIC_CAMERA

    warp = _stage1_config(parser.parse_args(["train-stage1", "--scenes", "d", "--out", "c", "--future-warp"]))
    assert warp.model.future_warp_camera == SYNTHETIC_CAMERA
    paper = _stage1_config(
        parser.parse_args(["train-stage1", "--scenes", "d", "--out", "c", "--preset", "paper"])
    )
    assert paper.lr == defaults.STAGE1_LR and paper.model.tokenizer.image_hw == defaults.IMAGE_HW_REAL


def test_missing_required_argument_exits():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train-stage1", "--scenes", "d"])


def test_tokenizer_preset_and_checkpoint_flags(tmp_path):
    from explorevla_rl.world_model.commands import _stage1_config, _tokenizer_config
    from explorevla_rl.world_model.config import TokenizerConfig

    parser = build_parser()
    base = ["train-stage1", "--scenes", "d", "--out", "c"]
    default = _stage1_config(parser.parse_args(base))
    assert default.model.tokenizer == TokenizerConfig() and default.tokenizer_checkpoint is None
    fine = _stage1_config(parser.parse_args([*base, "--tokenizer-preset", "fine", "--tokenizer-checkpoint",
                                             str(tmp_path / "tok")]))
    assert fine.model.tokenizer == TokenizerConfig.fine() and fine.tokenizer_checkpoint == tmp_path / "tok"
    old_flag = _stage1_config(parser.parse_args([*base, "--tokenizer", "t"]))  # the earlier name of the flag
    assert str(old_flag.tokenizer_checkpoint) == "t"
    tok_args = parser.parse_args(["train-tokenizer", "--scenes", "d", "--out", "t",
                                  "--tokenizer-preset", "fine"])
    assert _tokenizer_config(tok_args) == TokenizerConfig.fine()
    with pytest.raises(ValueError, match="--tokenizer-preset fine is a preset of the small 64 x 112 frames"):
        _stage1_config(parser.parse_args([*base, "--preset", "paper", "--tokenizer-preset", "fine"]))
    with pytest.raises(SystemExit):
        parser.parse_args([*base, "--tokenizer-preset", "coarse"])


def test_train_perception_writes_a_checkpoint_and_reports_r2(tmp_path, capsys):
    import json

    from explorevla_rl import cli
    from explorevla_rl.scenes.synthetic import generate_dataset
    from explorevla_rl.world_model.checkpoint import load_agent_perception, read_extra

    generate_dataset(tmp_path / "scenes", num_scenes=10, seed=0, test_fraction=0.3, image_hw=(16, 32))
    assert cli.main(["train-perception", "--scenes", str(tmp_path / "scenes"), "--out", str(tmp_path / "p"),
                     "--eval-split", "test", "--epochs", "2"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed) == {"train", "test"} and "r2_agent_0_distance_m" in printed["test"]
    net = load_agent_perception(tmp_path / "p")
    assert net.config.image_hw == (16, 32)
    extra = read_extra(tmp_path / "p")
    assert extra["split"] == "train" and extra["num_scenes"] == 7 and extra["r2"] == printed
    assert extra["num_training_scenes"] == 7 and extra["extra_scenes"] == []


def test_train_perception_learns_from_more_labelled_scenes_of_the_same_history(tmp_path, capsys):
    import json

    from explorevla_rl import cli
    from explorevla_rl.scenes.synthetic import generate_dataset
    from explorevla_rl.world_model.checkpoint import load_agent_perception, read_extra

    generate_dataset(tmp_path / "scenes", num_scenes=6, seed=0, test_fraction=0.34, image_hw=(16, 32),
                     past_frames=3)
    generate_dataset(tmp_path / "more", num_scenes=5, seed=9, test_fraction=0.4, image_hw=(16, 32),
                     past_frames=3)
    args = ["train-perception", "--scenes", str(tmp_path / "scenes"), "--out", str(tmp_path / "p"),
            "--extra-scenes", str(tmp_path / "more"), "--epochs", "1", "--frames", "3", "--inputs", "frames"]
    assert cli.main(args) == 0
    assert set(json.loads(capsys.readouterr().out)) == {"train"}
    extra = read_extra(tmp_path / "p")
    assert extra["num_scenes"] == 4 and extra["num_training_scenes"] == 9  # 4 own + all 5 of the other
    net = load_agent_perception(tmp_path / "p")
    assert (net.config.frames, net.config.inputs) == (3, "frames")
    generate_dataset(tmp_path / "short", num_scenes=2, seed=5, test_fraction=0.0, image_hw=(16, 32))
    assert cli.main([*args[:5], "--extra-scenes", str(tmp_path / "short")]) != 0
    assert re.search(r"the scenes of .*short have frames \(2, 3, 16, 32\) .* same --image-size and "
                     r"--past-frames", capsys.readouterr().err)

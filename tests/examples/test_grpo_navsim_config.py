"""The main job's stage-1 settings: what its flags put into `Stage1Config`."""

import importlib.util
from pathlib import Path

import pytest
import torch

from explorevla_rl.world_model.config import TokenizerConfig
from explorevla_rl.world_model.warp import SYNTHETIC_CAMERA

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _main_job(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    spec = importlib.util.spec_from_file_location("example_grpo_navsim", EXAMPLES / "grpo_navsim.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_main_job_passes_tokenizer_and_counterfactual_flags_to_stage1(monkeypatch, tmp_path):
    job = _main_job(monkeypatch)
    cpu = torch.device("cpu")
    default = job.stage1_config(job.parse_args([]), tmp_path / "scenes", tmp_path / "s1", device=cpu)
    assert default.model.tokenizer == TokenizerConfig() and default.pretrained_tokenizer
    assert default.counterfactuals_per_scene == 0 and default.counterfactual_max_shift_m == 0.0
    assert default.model.future_warp_camera is None
    args = job.parse_args(["--tokenizer-preset", "fine", "--train-tokenizer", "--counterfactuals", "16",
                           "--counterfactual-shift-m", "2", "--pretrain-steps", "1800", "--future-warp"])
    cfg = job.stage1_config(args, tmp_path / "scenes", tmp_path / "s1", device=cpu)
    assert cfg.model.tokenizer == TokenizerConfig.fine() and not cfg.pretrained_tokenizer
    assert cfg.model.future_warp_camera == SYNTHETIC_CAMERA
    settings = (cfg.counterfactuals_per_scene, cfg.counterfactual_max_shift_m, cfg.pretrain_steps)
    assert settings == (16, 2.0, 1800)


def test_the_main_job_refuses_perception_where_no_camera_only_residual_head_reads_it(monkeypatch, capsys):
    job = _main_job(monkeypatch)
    assert job.parse_args([]).perception and not job.parse_args(["--no-perception"]).perception
    # where nothing reads it, the default leaves it off; asking for it there is refused
    assert not job.parse_args(["--policy", "lora"]).perception
    assert not job.parse_args(["--privileged-agents"]).perception
    for flags, says in ((["--policy", "lora"], "--policy lora has none"),
                        (["--privileged-agents"], "already gives the head the true agents")):
        with pytest.raises(SystemExit):
            job.parse_args(["--perception", *flags])
        assert says in capsys.readouterr().err


def test_the_main_job_keeps_the_frames_its_perception_reads(monkeypatch, capsys, tmp_path):
    job = _main_job(monkeypatch)
    assert job.parse_args(["--no-perception"]).past_frames == 1  # the paper's: what stage 1 reads
    with_perception = job.parse_args([])
    assert (with_perception.past_frames, with_perception.perception_scenes) == (3, 4000)
    assert job.parse_args(["--past-frames", "1"]).past_frames == 1
    for flags, says in ((["--past-frames", "4"], "--past-frames: past_frames must be an int from 0 to 3"),
                        (["--perception-scenes", "-1"], "--perception-scenes must be >= 0, got -1")):
        with pytest.raises(SystemExit):
            job.parse_args(flags)
        assert says in capsys.readouterr().err
    # scenes already in --out with another history are refused by name, not silently mixed
    from explorevla_rl.scenes.synthetic import generate_dataset

    generate_dataset(tmp_path / "scenes", num_scenes=2, seed=0, test_fraction=0.5, image_hw=(16, 32))
    with pytest.raises(SystemExit, match=r"hold 2 camera frames each, the perception reads 4 \(--past-frames "
                                         r"3\): pass --past-frames 1 or --no-perception, or another --out"):
        job.prepare_scenes(job.parse_args(["--out", str(tmp_path)]))
    # without the perception the scenes there serve whatever their history
    plain = job.parse_args(["--out", str(tmp_path), "--no-perception"])
    assert job.prepare_scenes(plain) == tmp_path / "scenes"
    # a script with the main job's flags as a parent parser (examples/ablate_rewards.py) gets the same default
    parent = job.build_parser(add_help=False).parse_args(["--out", str(tmp_path / "other")])
    assert parent.past_frames is None and job.wanted_past_frames(parent) == 3


def test_the_main_job_starts_from_the_shipped_perception_unless_told_to_train_one(monkeypatch, tmp_path):
    job = _main_job(monkeypatch)
    calls = []
    monkeypatch.setattr(job, "split_quality", lambda net, scenes, split: {"r2_x": 1.0})
    measured = {"train": {"r2_x": 1.0}, "test": {"r2_x": 1.0}}
    monkeypatch.setattr(job, "train_perception_checkpoint",
                        lambda *a, **k: calls.append(k) or (None, measured))
    cpu = torch.device("cpu")
    path, _ = job.prepare_perception(job.parse_args(["--out", str(tmp_path)]), tmp_path / "scenes", cpu)
    assert path.name == "agent_perception" and not calls  # the package's weights, nothing trained
    monkeypatch.setattr(job, "generate_dataset", lambda out, **k: calls.append(("generate", k)))
    args = job.parse_args(["--out", str(tmp_path), "--train-perception", "--perception-scenes", "7"])
    path, _ = job.prepare_perception(args, tmp_path / "scenes", cpu)
    assert path == tmp_path / "perception"
    generated, trained = calls
    assert (generated[1]["num_scenes"], generated[1]["seed"], generated[1]["past_frames"]) == (7, 101, 3)
    assert trained["extra_scenes"] == [tmp_path / "perception_scenes"]

"""``torchrun -m explorevla_rl.cli grpo`` on 2 gloo ranks trains what the same command trains alone."""

import sys
from pathlib import Path

import pytest
import torch

from explorevla_rl.training.checkpoint import read_training_state

from .launch import run_to_end

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.slow
@pytest.mark.parametrize("reward", ["pdms", "safety_gated"])
def test_torchrun_cli_grpo_equals_one_process(tmp_path, reward):
    from explorevla_rl.scenes.synthetic.generate import generate_dataset
    from explorevla_rl.world_model.checkpoint import save_checkpoint
    from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    from explorevla_rl.world_model.model import UnifiedModel
    from explorevla_rl.world_model.normalizer import EntropyNormalizer

    scenes = generate_dataset(tmp_path / "scenes", num_scenes=10, seed=0, test_fraction=0.2)
    torch.manual_seed(0)
    model = UnifiedModel(ModelConfig(tokenizer=TokenizerConfig(image_hw=(64, 112)), dim=16, num_layers=1,
                                     num_heads=2))
    normalizer = EntropyNormalizer()  # fixed bounds, as train-stage1 calibrates them
    normalizer.calibrate(torch.tensor([0.0, 1.0]), torch.tensor([5.0, 10.0]))
    save_checkpoint(tmp_path / "stage1", model, normalizer)
    args = ["-m", "explorevla_rl.cli", "grpo", "--preset", "small_cpu", "--scenes", str(scenes),
            "--stage1-checkpoint", str(tmp_path / "stage1"), "--steps", "2", "--group-size", "4",
            "--batch-size", "16", "--minibatch-size", "8", "--reward", reward, "--device", "cpu",
            "--logger", "none", "--no-progress", "--eval-max-scenes", "2", "--checkpoint-every", "0"]
    run_to_end([sys.executable, *args, "--out-dir", str(tmp_path / "one")], timeout_s=300)
    run_to_end([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", *args,
                "--out-dir", str(tmp_path / "two")], timeout_s=300)
    one = read_training_state(tmp_path / "one" / "checkpoints" / "last.pt")
    two = read_training_state(tmp_path / "two" / "checkpoints" / "last.pt")
    assert one["trainable"].keys() == two["trainable"].keys()
    for name, value in one["trainable"].items():
        torch.testing.assert_close(two["trainable"][name], value, rtol=0.0, atol=1e-5, msg=name)
    a, b = one["position"]["history"], two["position"]["history"]
    for key in ("reward/total", "reward/pdms", "policy/kl_ref"):
        assert [h[key] for h in b] == pytest.approx([h[key] for h in a], rel=1e-5, abs=1e-7), key
    assert (tmp_path / "two" / "summary.json").is_file()

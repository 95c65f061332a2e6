"""Tiny GRPO and stage-1 runs for the data-parallel tests: run under torchrun, or called in one process.

``python -m torch.distributed.run --standalone --nproc_per_node=2 ddp_job.py grpo TMP OUT RESULT``: every
rank writes ``RESULT.rank<r>.pt`` holding the run's history and its final trainable parameters.
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import torch

from explorevla_rl.distributed import distributed_session
from explorevla_rl.scenes.scene import Scene, stack_scenes
from explorevla_rl.training.checkpoint import read_training_state
from explorevla_rl.training.config import small_cpu
from explorevla_rl.training.grpo import train_grpo
from explorevla_rl.training.stage1 import train_stage1
from explorevla_rl.world_model.checkpoint import load_checkpoint, save_checkpoint
from explorevla_rl.world_model.config import ModelConfig, Stage1Config, TokenizerConfig
from explorevla_rl.world_model.data import SceneArrays
from explorevla_rl.world_model.model import UnifiedModel

IMAGE_HW = (16, 16)


def make_stage1_checkpoint(path: Path) -> Path:
    torch.manual_seed(0)
    cfg = ModelConfig(tokenizer=TokenizerConfig(image_hw=IMAGE_HW, codebook_size=16), dim=16, num_layers=1,
                      num_heads=2)
    return save_checkpoint(path, UnifiedModel(cfg))


def scenes(n: int = 8) -> Scene:
    """Scenes that differ in speed and command (so the policy's plans differ between groups)."""
    out = []
    for i in range(n):
        s = Scene.blank(token=f"s{i}", image_hw=IMAGE_HW)
        s.ego_velocity_mps = s.ego_velocity_mps + float(i)
        s.command = torch.tensor(i % 4)
        out.append(s)
    return stack_scenes(out)


def progress_reward(td, scenes):
    """Toy quality term: closeness of the x coordinates to 1, 2, ..., 8 m (higher is better)."""
    target = torch.arange(1, 9, dtype=td["action"].dtype, device=td["action"].device)
    return -(td["action"][:, :, 0] - target).pow(2).mean(-1)


progress_reward.name = "pdms"


def rank1_nan_reward(td, scenes):
    """NaN on rank 1's rows only (the skip decision must reach rank 0 too)."""
    bad = torch.distributed.is_initialized() and torch.distributed.get_rank() == 1
    return torch.full((td.shape[0],), float("nan") if bad else 0.0)


rank1_nan_reward.name = "rank1_nan"


def no_eval(actor, config):
    return {"pdms": 0.5}


def grpo_config(tmp: Path, out: Path, **changes):
    values = dict(group_size=4, batch_size=16, minibatch_size=8, steps=3, epochs=2, reward="pdms",
                  out_dir=str(out), stage1_checkpoint=str(tmp / "stage1"), lora_rank=2, lora_alpha=4,
                  checkpoint_every=2, progress=False, learning_rate=1e-2, logger="none", device="cpu")
    values.update(changes)
    return small_cpu(**values)


def run_grpo(tmp: Path, out: Path, *, reward: list | None = None, **changes) -> dict:
    summary = train_grpo(grpo_config(tmp, out, **changes), scenes=scenes(),
                         reward=reward or [progress_reward], eval_fn=no_eval)
    trainable = read_training_state(summary["checkpoint"])["trainable"]
    return {"history": summary["history"], "trainable": trainable}


def stage1_arrays(n: int, seed: int) -> SceneArrays:
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        s = Scene.blank(image_hw=IMAGE_HW, token=f"s{i}")
        s.camera_image = torch.randint(0, 256, (2, 3, *IMAGE_HW), generator=g, dtype=torch.uint8)
        s.camera_depth_m = torch.rand(2, *IMAGE_HW, generator=g) * 30 + 1
        s.future_image = torch.randint(0, 256, (1, 3, *IMAGE_HW), generator=g, dtype=torch.uint8)
        s.future_depth_m = torch.rand(1, *IMAGE_HW, generator=g) * 30 + 1
        speed = 2.0 + 8.0 * float(torch.rand((), generator=g))
        s.expert_poses = torch.stack([torch.arange(1, 9.0) * speed * 0.5, torch.zeros(8), torch.zeros(8)],
                                     -1).double()
        s.ego_velocity_mps = torch.tensor([[speed, 0.0]] * 4, dtype=torch.float64)
        s.command = torch.tensor(i % 4)
        out.append(s)
    return SceneArrays.from_scenes(stack_scenes(out))


def stage1_config(out: Path, **changes) -> Stage1Config:
    model = ModelConfig(tokenizer=TokenizerConfig(image_hw=IMAGE_HW, codebook_size=16), dim=16, num_layers=1,
                        num_heads=2)
    values = dict(scenes=out / "unused", out=out, model=model, tokenizer_steps=2, pretrain_steps=2,
                  sft_steps=2, batch_size=4, checkpoint_every=2, log_every=1, calibration_scenes=4,
                  progress=False)
    values.update(changes)
    return Stage1Config(**values)


def run_stage1(out: Path, **changes) -> dict:
    path = train_stage1(stage1_config(out, **changes), train_arrays=stage1_arrays(8, 0),
                        test_arrays=stage1_arrays(4, 1))
    model, _ = load_checkpoint(path)
    return {"params": {k: v.detach().clone() for k, v in model.state_dict().items()}}


def main(argv: list[str]) -> None:
    """``ddp_job.py KINDS TMP OUT RESULT``: KINDS is a comma-separated list of the runs below."""
    kinds, tmp, out, result = argv[1].split(","), Path(argv[2]), Path(argv[3]), argv[4]
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore", message="calibration gave high bound")  # a 4-step model
    payload = {}
    with distributed_session():  # one process group for both runs (the runs reuse it)
        for kind in kinds:
            if kind == "grpo":
                payload[kind] = run_grpo(tmp, out / "grpo")
            elif kind == "grpo_stop":  # killed-like after 2 of 4 steps, checkpoint every step
                payload[kind] = run_grpo(tmp, out / "resumed", steps=4, checkpoint_every=1, stop_after=2)
            elif kind == "grpo_four":  # the same 4 steps without a stop
                payload[kind] = run_grpo(tmp, out / "straight", steps=4, checkpoint_every=1)
            elif kind == "grpo_resume":
                payload[kind] = run_grpo(tmp, out / "resumed", steps=4, checkpoint_every=1, resume=True)
            elif kind == "grpo_nan":
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    payload[kind] = run_grpo(tmp, out / "nan", steps=2, checkpoint_every=0,
                                             reward=[progress_reward, rank1_nan_reward])
                payload[kind]["warnings"] = [str(w.message) for w in caught]
            elif kind == "stage1":
                payload[kind] = run_stage1(out / "stage1")
            elif kind == "stage1_more":  # resume the finished stage-1 run with 2 more SFT steps
                payload[kind] = run_stage1(out / "stage1", sft_steps=4, resume=True)
            else:
                raise SystemExit(f"unknown job {kind!r}; use grpo, grpo_stop, grpo_four, grpo_resume, "
                                 "grpo_nan, stage1 or stage1_more")
    torch.save(payload, f"{result}.rank{os.environ.get('RANK', '0')}.pt")


if __name__ == "__main__":
    main(sys.argv)

"""Closed-loop GRPO end to end on a tiny model: episodes of groups, advantages per episode, resume."""

import torch

from explorevla_rl.sim.scenario import build_scenario
from explorevla_rl.sim.source import ScenarioSet
from explorevla_rl.training.checkpoint import read_training_state
from explorevla_rl.training.closed_loop_grpo import ClosedLoopSettings, train_closed_loop_grpo
from explorevla_rl.training.config import small_cpu
from explorevla_rl.world_model.checkpoint import save_checkpoint
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.model import UnifiedModel

HW = (16, 16)


def _setup(tmp_path, **changes):
    torch.manual_seed(0)
    cfg = ModelConfig(
        tokenizer=TokenizerConfig(image_hw=HW, codebook_size=16), dim=16, num_layers=1, num_heads=2
    )
    save_checkpoint(tmp_path / "stage1", UnifiedModel(cfg))
    values = dict(
        group_size=2,
        batch_size=4,
        minibatch_size=2,
        steps=2,
        epochs=1,
        out_dir=str(tmp_path / "run"),
        stage1_checkpoint=str(tmp_path / "stage1"),
        lora_rank=2,
        lora_alpha=4,
        checkpoint_every=1,
        progress=False,
        learning_rate=1e-2,
        env="closed_loop",
        device="cpu",
    )
    values.update(changes)
    return small_cpu(**values)


def _scenarios():
    return ScenarioSet([build_scenario(seed=s, road_type="straight", duration_s=1.0) for s in (41, 42)])


def _train(config):
    settings = ClosedLoopSettings(duration_s=1.0)
    return train_closed_loop_grpo(
        config, scenes=_scenarios(), eval_fn=lambda a, c: {"cls": 0.5}, settings=settings
    )


def test_closed_loop_grpo_updates_and_resumes_to_the_same_parameters(tmp_path):
    config = _setup(tmp_path)
    first = _train(config)
    assert [h["step"] for h in first["history"]] == [1, 2]
    for key in ("closed_loop/cls", "loss/objective", "policy/ess", "train/steps_per_episode"):
        assert key in first["history"][-1]
    done = read_training_state(config.checkpoint_path)["trainable"]
    # a run stopped after one step and resumed ends with the same adapters
    other = config.replace(out_dir=str(tmp_path / "other"), stop_after=1)
    _train(other)
    _train(other.replace(stop_after=None, resume=True))
    resumed = read_training_state(other.checkpoint_path)["trainable"]
    assert all(torch.equal(done[k], resumed[k]) for k in done)

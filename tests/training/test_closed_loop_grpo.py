"""Closed-loop GRPO end to end on a tiny model: episodes of groups, advantages per episode, resume."""

import pytest
import torch

from explorevla_rl.sim.builder import build_scenario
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
        bc_coef=0.0,  # the preset's behaviour cloning needs logged experts, which closed loop lacks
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


def test_closed_loop_grpo_logs_its_episodes_and_updates_the_adapters(tmp_path):
    # a wide sampling std: the untrained model's episodes differ within a group (the advantage is not 0)
    config = _setup(tmp_path, steps=1, checkpoint_every=0, noise="per_pose", min_log_std=0.5)
    summary = _train(config)
    last = summary["history"][-1]
    assert last["advantage/abs_mean"] > 0
    for key in ("closed_loop/cls", "closed_loop/route_completion", "loss/objective", "policy/ess",
                "train/steps_per_episode"):
        assert key in last
    assert 1 <= last["train/steps_per_episode"] <= 2  # 1 s episodes: at most two 0.5 s steps
    trained = read_training_state(config.checkpoint_path)["trainable"]
    # peft starts every adapter's B matrix at zero: an update moves them
    assert any(bool(v.abs().sum() > 0) for k, v in trained.items() if "lora_B" in k)


@pytest.mark.slow  # three short training runs
def test_closed_loop_grpo_resumes_to_the_same_parameters(tmp_path):
    config = _setup(tmp_path)
    _train(config)
    done = read_training_state(config.checkpoint_path)["trainable"]
    # a run stopped after one step and resumed ends with the same adapters
    other = config.replace(out_dir=str(tmp_path / "other"), stop_after=1)
    _train(other)
    _train(other.replace(stop_after=None, resume=True))
    resumed = read_training_state(other.checkpoint_path)["trainable"]
    assert all(torch.equal(done[k], resumed[k]) for k in done)


def test_closed_loop_grpo_refuses_behaviour_cloning(tmp_path):
    # a closed-loop episode leaves the log after its first step: no expert trajectory for later rows
    config = _setup(tmp_path, steps=1, bc_coef=1.0)
    match = r"bc_coef=1\.0: behaviour cloning needs a logged expert.*set bc_coef=0"
    with pytest.raises(ValueError, match=match):
        _train(config)

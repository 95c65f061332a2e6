"""`GRPOConfig.bonus_signal`: which world-model signal the exploration bonus of a GRPO run reads."""

from __future__ import annotations

import pytest
import torch

from explorevla_rl import schema
from explorevla_rl.training import builders
from explorevla_rl.training.config import GRPOConfig
from explorevla_rl.training.grpo import train_grpo
from explorevla_rl.world_model.checkpoint import load_checkpoint, save_checkpoint
from explorevla_rl.world_model.normalizer import EntropyNormalizer

from .test_workers import make_run, run_config

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def run_files(tmp_path_factory):
    """Scenes and a stage 1 whose checkpoint holds one calibrated normalizer per signal."""
    root = tmp_path_factory.mktemp("bonus_signal")
    scenes, stage1 = make_run(root)
    model, entropy = load_checkpoint(stage1)
    gain = EntropyNormalizer(signal="entropy_gain")
    gain.calibrate(torch.tensor([-0.02, 0.0, 0.02]), torch.tensor([0.10, 0.20, 0.30]))
    both = save_checkpoint(root / "stage1_both", model, entropy, extra_normalizers={"entropy_gain": gain})
    bounds = {"entropy": (entropy.low, entropy.high), "entropy_gain": (gain.low, gain.high)}
    return scenes, stage1, both, bounds


def test_an_unknown_signal_is_refused_with_the_choices():
    with pytest.raises(ValueError, match=r"bonus_signal='gain' is not one of \('entropy', 'entropy_gain'\)"):
        GRPOConfig(bonus_signal="gain")


@pytest.mark.parametrize("signal", ["entropy", "entropy_gain"])
def test_the_bonus_reads_the_signal_with_the_checkpoints_normalizer_of_it(run_files, tmp_path, signal):
    scenes, _, both, bounds = run_files
    assert bounds["entropy"] != bounds["entropy_gain"]
    config = run_config(tmp_path, scenes, both, bonus_signal=signal)
    model, normalizer = builders.build_model(config, CPU)
    assert normalizer.signal == signal and (normalizer.low, normalizer.high) == bounds[signal]
    (built,) = builders.bonus_terms(builders.build_reward(config, model, normalizer))
    for bonus in (built, builders.frozen_stage1_bonus(config)):
        assert bonus.signal == signal and bonus.normalizer.signal == signal


def test_a_signal_the_checkpoint_has_no_normalizer_for_is_refused_naming_both(run_files, tmp_path):
    scenes, entropy_only, _, _ = run_files
    config = run_config(tmp_path, scenes, entropy_only, bonus_signal="entropy_gain")
    match = (r"bonus_signal='entropy_gain': the stage-1 checkpoint .* holds normalizers of \['entropy'\] "
             r"only; retrain stage 1 .* or set bonus_signal \(--bonus-signal\)")
    with pytest.raises(ValueError, match=match):
        builders.build_model(config, CPU)
    with pytest.raises(ValueError, match=match):
        builders.frozen_stage1_bonus(config)
    pdms_only = config.replace(reward="pdms")  # no bonus: the signal is not read
    model, _ = builders.build_model(pdms_only, CPU)
    assert builders.build_reward(pdms_only, model, None).terms


def test_a_run_with_the_gain_signal_writes_the_gain_entropy_and_its_bonus(run_files, tmp_path):
    scenes, _, both, _ = run_files
    config = run_config(tmp_path, scenes, both, bonus_signal="entropy_gain", policy="residual",
                        min_log_std=None, noise="kinematic", steps=1, lora_rank=8)
    model, normalizer = builders.build_model(config, CPU)
    env = builders.build_env(config, None, builders.build_reward(config, model, normalizer), CPU)
    td = builders.build_actor(model, config)(env.reset())
    terms = env.step(td)[schema.REWARD_TERMS_KEY]
    gain = terms[schema.ENTROPY_TERM]  # the gain: entropy of each candidate minus that of the model's plan
    assert gain.shape == (config.batch_size,) and torch.isfinite(gain).all()
    assert gain.abs().max() < 0.5  # the plain entropy of this untrained model is near ln 16 = 2.77 nats
    assert torch.allclose(terms[schema.BONUS_TERM], normalizer(gain).to(terms[schema.BONUS_TERM].dtype))
    summary = train_grpo(config, eval_fn=lambda actor, config: {"pdms": 0.0})
    assert summary["history"][-1]["step"] == 1
    resumed = config.replace(resume=True, steps=2)
    assert builders.build_model(resumed, CPU)  # the same signal: resumes
    with pytest.raises(ValueError, match=r"trained with bonus_signal='entropy_gain', this run asks for "
                                         r"bonus_signal='entropy'; resume with --bonus-signal entropy_gain"):
        builders.build_model(resumed.replace(bonus_signal="entropy"), CPU)

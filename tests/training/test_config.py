import math

import pytest

from explorevla_rl import defaults
from explorevla_rl.training.config import GRPOConfig, paper, small_cpu


def test_paper_preset_uses_the_paper_defaults():
    c = paper()
    assert (c.group_size, c.kl_coef, c.clip_epsilon, c.safety_delta, c.bonus_weight, c.lora_rank,
            c.learning_rate) == (defaults.GROUP_SIZE, defaults.KL_COEF, defaults.CLIP_EPSILON,
                                 defaults.SAFETY_DELTA, defaults.BONUS_WEIGHT, defaults.LORA_RANK,
                                 defaults.STAGE2_LR)


def test_small_cpu_keeps_the_method_settings_and_accepts_overrides():
    c = small_cpu(steps=5, seed=3)
    assert c.steps == 5 and c.seed == 3
    assert c.group_size == defaults.GROUP_SIZE and c.safety_delta == defaults.SAFETY_DELTA
    assert c.scenes_per_batch * c.group_size == c.batch_size
    assert paper().min_log_std is None and paper().noise == "per_pose"
    assert c.noise == "kinematic" and c.min_log_std is None and c.kl_estimator == "analytic"
    assert small_cpu(noise="per_pose").min_log_std == -2.0  # per-pose noise gets the preset's std floor
    assert small_cpu(noise="per_pose", min_log_std=-1.0).min_log_std == -1.0
    assert c.policy == "lora" and paper().policy == "lora"


def test_the_residual_preset_changes_only_its_settings_and_yields_to_overrides():
    residual = small_cpu(policy="residual")
    assert (residual.scenes_per_batch, residual.steps, residual.learning_rate) == (32, 600, 1e-2)
    assert residual.lr_schedule == "cosine" and small_cpu().lr_schedule == "constant"
    assert (residual.kl_coef, residual.hold_coef, residual.bc_coef) == (0.0, 0.0, 0.0)
    assert residual.advantage_scale == "batch"
    noise = residual.noise_model()  # speed, a narrow direction offset and the step to the degree-2 fit
    assert noise.explore_direction and noise.direction_std_rad == (0.005, 0.005)
    assert (noise.smoothing_std, noise.smoothing_degree) == (0.5, 2) and small_cpu().noise_settings == {}
    assert noise.num_coefficients == 5
    assert residual.clip_epsilon == small_cpu().clip_epsilon and residual.reward == small_cpu().reward
    assert small_cpu(policy="residual", steps=7, learning_rate=3e-3).steps == 7
    assert small_cpu(policy="residual", learning_rate=3e-3).learning_rate == 3e-3


@pytest.mark.parametrize(("changes", "match"), [
    (dict(group_size=6, batch_size=32), r"batch_size=32 is not a multiple of group_size=6.*e\.g\. 30"),
    (dict(minibatch_size=12, batch_size=48), r"minibatch_size=12 is not a multiple of group_size=8"),
    (dict(minibatch_size=24, batch_size=32), r"minibatch_size=24 does not divide batch_size=32"),
    (dict(group_size=1, batch_size=4, minibatch_size=4), r"group_size=1.*>= 2"),
    (dict(learning_rate=0.0), r"learning_rate must be > 0 \(a finite number\), got 0.0; the paper uses"),
    (dict(clip_epsilon=1.5), r"clip_epsilon must be in \(0, 1\) \(a finite number\), got 1.5"),
    (dict(safety_delta=1.2), r"safety_delta must be in \[0, 1\] .*got 1.2"),
    (dict(reward="l2"), r"reward: no reward term named 'l2': known names are \[.*'pdm'.*'safety_gated'"),
    (dict(reward=None), r"reward=None needs reward_terms"),
    (dict(reward_terms=("pdm:x1", "nope:0.5")), r"reward_terms: no reward term named 'nope'"),
    (dict(reward_terms=("pdm:inf",)), r"the weight 'inf' must be a finite number"),
    (dict(kl_estimator="k4"), r"kl_estimator='k4' is not one of \('k1', 'k2', 'k3', 'analytic'\)"),
    (dict(hold_coef=float("nan")), r"hold_coef must be >= 0 \(a finite number\), got nan"),
    (dict(bc_coef=-1.0), r"bc_coef must be >= 0 \(a finite number\), got -1.0"),
    (dict(noise="smooth"), r"noise='smooth' is not one of \('per_pose', 'time_basis', 'kinematic'\)"),
    (dict(noise="kinematic", min_log_std=None, noise_settings={"x_std_m": [1.0]}),
     r"noise_settings \['x_std_m'\] are not settings of noise='kinematic'; it takes \['degree', 'speed_std"),
    (dict(noise="kinematic", min_log_std=-2.0), r"min_log_std=-2.0 floors the per-pose Gaussian's std"),
    (dict(probe_every=-1), r"probe_every=-1 must be >= 0"),
    (dict(policy="full"), r"policy='full' is not one of \('lora', 'residual'\)"),
    (dict(policy="residual", min_log_std=-2.0), r"min_log_std=-2.0 floors the stage-1 model's std, which "
                                                r"policy='residual' keeps frozen"),
    (dict(probe_scenes=0), r"probe_scenes=0 must be a positive integer"),
    (dict(device="gpu0"), r"device='gpu0'"),
    (dict(steps=0), r"steps=0 must be a positive integer"),
    (dict(eval_every=-1), r"eval_every=-1 must be >= 0"),
    (dict(min_log_std=5.0), r"min_log_std must be in \[-20.0, 2.0\] .*got 5.0; a plausible log standard"),
    (dict(collector_workers=3), r"collector_workers=3 does not divide the 4 scenes of a collection"),
    (dict(collector_workers=True), r"collector_workers=True must be an int >= 0"),
    (dict(collector_backend="mpi"), r"collector_backend='mpi' is not one of \('process', 'ray'\)"),
])
def test_bad_values_name_the_field(changes, match):
    with pytest.raises(ValueError, match=match):
        GRPOConfig(**changes)


def test_replace_validates_and_dict_round_trip():
    c = small_cpu(lora_target_modules=["q_proj", "v_proj"])
    assert c.lora_target_modules == ("q_proj", "v_proj")
    assert GRPOConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="batch_size=20"):
        c.replace(batch_size=20)
    with pytest.raises(ValueError, match=r"unknown GRPOConfig field\(s\) \['colour'\]"):
        GRPOConfig.from_dict({"colour": 1})


def test_reward_terms_round_trip_and_accept_names_and_import_paths():
    config = paper(reward=None, reward_terms=["pdm", "lane_centering_reward:LaneCentering:0.1"])
    assert config.reward_terms == ("pdm", "lane_centering_reward:LaneCentering:0.1")  # a list becomes a tuple
    assert GRPOConfig.from_dict(config.to_dict()) == config


def test_noise_settings_values_are_checked_when_the_model_is_built():
    config = small_cpu(noise="kinematic", min_log_std=None, noise_settings={"speed_std_mps": [1.0]})
    with pytest.raises(ValueError, match=r"noise='kinematic'.*speed_std_mps needs one std per time-basis "
                                         r"coefficient \(degree=2\)"):
        config.noise_model()


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name", ["learning_rate", "weight_decay", "max_grad_norm", "clip_epsilon",
                                  "clip_epsilon_high", "kl_coef", "lora_alpha", "min_log_std", "safety_delta",
                                  "bonus_weight", "hold_coef", "bc_coef"])
def test_every_float_field_refuses_nan_and_inf_by_name(name, value):
    """NaN passed every `< 0` check (kl_coef=nan trained with loss/kl 0.0 and wrote NaN to summary.json)."""
    with pytest.raises(ValueError, match=rf"^{name} must .*\(a finite number\), got {value!r}"):
        GRPOConfig(**{name: value})


def test_the_grpo_command_refuses_a_nan_flag_as_argparse_does(capsys):
    from explorevla_rl.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["grpo", "--preset", "small_cpu", "--kl-coef", "nan"])
    assert exit_.value.code == 2
    assert "argument --kl-coef: 'nan' is not a finite number" in capsys.readouterr().err

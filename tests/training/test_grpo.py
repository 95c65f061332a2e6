"""The GRPO loop end to end on a tiny model and hand-made scenes (test-only reward and evaluation)."""

import copy
import json
import os
import signal
import subprocess
import sys
import textwrap

import pytest
import torch

from explorevla_rl.scenes.scene import Scene, stack_scenes
from explorevla_rl.training.checkpoint import read_training_state
from explorevla_rl.training.config import small_cpu
from explorevla_rl.training.grpo import train_grpo
from explorevla_rl.training.guards import NonFiniteBatchWarning
from explorevla_rl.world_model.checkpoint import save_checkpoint
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.model import UnifiedModel

IMAGE_HW = (16, 16)


def _stage1(path):
    torch.manual_seed(0)
    cfg = ModelConfig(tokenizer=TokenizerConfig(image_hw=IMAGE_HW, codebook_size=16), dim=16, num_layers=1,
                      num_heads=2)
    return save_checkpoint(path, UnifiedModel(cfg))


def _scenes():
    return stack_scenes([Scene.blank(token=f"s{i}", image_hw=IMAGE_HW) for i in range(6)])


def progress_reward(td, scenes):
    """Toy quality term: closeness of the x coordinates to 1, 2, ..., 8 m (higher is better)."""
    target = torch.arange(1, 9, dtype=td["action"].dtype, device=td["action"].device)
    return -(td["action"][:, :, 0] - target).pow(2).mean(-1)


progress_reward.name = "pdms"
progress_reward.quality_entry = "pdms"  # the reward's quality part, as PDMReward's score is


def smoothness_reward(td, scenes):
    """Toy comfort-only term (no quality entry): minus the squared second difference of the x coordinates."""
    x = td["action"][:, :, 0]
    return -(x[:, 2:] - 2 * x[:, 1:-1] + x[:, :-2]).pow(2).mean(-1)


smoothness_reward.name = "smoothness"


def _eval(actor, config):
    return {"pdms": 0.5}


def _config(tmp_path, **changes):
    values = dict(group_size=4, batch_size=8, minibatch_size=4, steps=4, epochs=2, reward="pdms",
                  out_dir=str(tmp_path / "run"), stage1_checkpoint=str(tmp_path / "stage1"), lora_rank=2,
                  lora_alpha=4, checkpoint_every=2, progress=False, learning_rate=1e-2)
    values.update(changes)
    return small_cpu(**values)


def _train(config):
    return train_grpo(config, scenes=_scenes(), reward=[progress_reward], eval_fn=_eval)


def test_a_reward_without_a_quality_term_trains_and_its_quality_diagnostics_are_not_logged(tmp_path):
    _stage1(tmp_path / "stage1")
    config = _config(tmp_path, steps=3, checkpoint_every=0)
    summary = train_grpo(config, scenes=_scenes(), reward=[smoothness_reward], eval_fn=_eval)
    history = summary["history"]
    assert [h["step"] for h in history] == [1, 2, 3]
    assert "reward/smoothness" in history[-1] and "policy/kl_ref" in history[-1]
    assert all("advantage/bonus_share" not in h for h in history)  # n/a: it needs a quality part
    assert history[-1]["reward/total"] == pytest.approx(history[-1]["reward/smoothness"])


def _trainable(path):
    return read_training_state(path)["trainable"]


def test_loop_logs_every_scalar_and_improves_the_toy_reward(tmp_path):
    _stage1(tmp_path / "stage1")
    summary = _train(_config(tmp_path, steps=6, checkpoint_every=0, epochs=1, minibatch_size=8))
    history = summary["history"]
    assert [h["step"] for h in history] == [1, 2, 3, 4, 5, 6]
    for key in ("reward/total", "reward/pdms", "reward/gate_open", "advantage/bonus_share", "policy/kl_ref",
                "policy/clip_fraction", "optim/learning_rate", "perf/scenes_per_s", "optim/grad_norm"):
        assert key in history[0], key
    assert history[0]["policy/ratio_max"] == pytest.approx(1.0, abs=1e-6)  # one update per step: ratio 1
    assert history[0]["advantage/bonus_share"] == 0.0  # PDMS-only reward: no bonus
    assert history[-1]["reward/total"] > history[0]["reward/total"]
    csv = tmp_path / "run" / "logs" / "grpo" / "scalars" / "reward" / "total.csv"
    assert len(csv.read_text().splitlines()) == 6
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert set(saved["evals"]) == {"0", "6"} and saved["steps"] == 6


def test_the_cosine_schedule_sets_each_steps_learning_rate(tmp_path):
    _stage1(tmp_path / "stage1")
    summary = _train(_config(tmp_path, steps=3, checkpoint_every=0, lr_schedule="cosine"))
    rates = [h["optim/learning_rate"] for h in summary["history"]]
    assert rates == pytest.approx([1e-2, 0.55e-2, 0.1e-2])  # base, half way, a tenth


def test_interrupted_and_resumed_run_ends_with_identical_parameters(tmp_path):
    _stage1(tmp_path / "stage1")
    straight = _train(_config(tmp_path, out_dir=str(tmp_path / "straight")))
    # stop after 3 steps without a clean shutdown: the last checkpoint is the one of step 2
    first = _train(_config(tmp_path, out_dir=str(tmp_path / "killed"), stop_after=3))
    assert first["stopped_early"] and read_training_state(first["checkpoint"])["position"]["step"] == 2
    resumed = _train(_config(tmp_path, out_dir=str(tmp_path / "killed"), resume=True))
    assert [h["step"] for h in resumed["history"]] == [1, 2, 3, 4]
    a, b = _trainable(straight["checkpoint"]), _trainable(resumed["checkpoint"])
    assert a.keys() == b.keys() and len(a) > 0
    for name in a:
        assert torch.equal(a[name], b[name]), name
    # and the run really trained: the adapters moved away from their initial values
    assert any(float(v.abs().sum()) > 0 for k, v in a.items() if "lora_B" in k)


class _StatePlanner(torch.nn.Module):
    """A policy of one's own: trajectory [8, 3] from the ego status, a learned std."""

    def __init__(self):
        super().__init__()
        self.net = torch.nn.Linear(8, 24)
        self.log_std = torch.nn.Parameter(torch.full((8, 3), -1.0))

    def forward(self, state):
        loc = self.net(state).unflatten(-1, (8, 3))
        return loc, self.log_std.exp().expand_as(loc)


def _own_actor():
    from tensordict.nn import TensorDictModule
    from torchrl.modules import ProbabilisticActor
    from torchrl.modules.distributions import IndependentNormal

    torch.manual_seed(0)
    module = TensorDictModule(_StatePlanner(), in_keys=[("observation", "state")], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"],
                              distribution_class=IndependentNormal,
                              distribution_kwargs={"event_dim": 2, "tanh_loc": False}, return_log_prob=True,
                              log_prob_key="action_log_prob")


def _train_own(config):
    actor = _own_actor()
    reference = copy.deepcopy(actor).requires_grad_(False)
    summary = train_grpo(config, scenes=_scenes(), reward=[progress_reward], eval_fn=_eval, actor=actor,
                         reference_actor=reference)
    return summary, actor


def test_the_residual_policy_trains_only_its_head_and_its_checkpoint_loads_back(tmp_path):
    from explorevla_rl.policies import ResidualPlanner
    from explorevla_rl.training.builders import load_policy_model
    from explorevla_rl.world_model.checkpoint import load_checkpoint

    _stage1(tmp_path / "stage1")
    config = _config(tmp_path, policy="residual", noise="kinematic", steps=6, checkpoint_every=0,
                     noise_settings={"explore_direction": False}, advantage_scale="batch", kl_coef=0.01,
                     kl_estimator="analytic")
    summary = _train(config)
    history = summary["history"]
    assert history[-1]["reward/total"] > history[0]["reward/total"]
    assert history[-1]["policy/kl_ref"] > 0  # the reference is stage 1, which it has left
    trained = load_policy_model(summary["checkpoint"])
    assert isinstance(trained, ResidualPlanner)
    assert sorted(_trainable(summary["checkpoint"])) == ["head.0.bias", "head.0.weight", "head.2.bias",
                                                         "head.2.weight"]
    assert float(trained.head[-1].bias.abs().sum()) > 0  # the head learnt
    stage1, _ = load_checkpoint(tmp_path / "stage1")
    for (name, frozen), (_, kept) in zip(stage1.named_parameters(), trained.planner.named_parameters()):
        assert torch.equal(frozen, kept), name  # the planner never moved


def test_a_residual_head_that_reads_the_plan_loads_back_reading_it(tmp_path):
    from explorevla_rl import schema
    from explorevla_rl.training.builders import load_policy_model

    _stage1(tmp_path / "stage1")
    config = _config(tmp_path, policy="residual", noise="kinematic", steps=2, checkpoint_every=0,
                     noise_settings={"explore_direction": False}, advantage_scale="batch", kl_coef=0.0,
                     residual_reads_plan=True)
    trained = load_policy_model(_train(config)["checkpoint"])
    assert trained.reads_plan and trained.head[0].in_features == schema.STATE_DIM + schema.NUM_POSES * 3
    match = "trained with residual_reads_plan=True, this run builds residual_reads_plan=False"
    with pytest.raises(ValueError, match=match):
        _train(config.replace(residual_reads_plan=False, resume=True, steps=3))


def test_a_residual_head_with_agent_perception_loads_back_reading_it(tmp_path):
    from explorevla_rl import schema
    from explorevla_rl.training.builders import load_policy_model
    from explorevla_rl.world_model.agent_perception import AgentPerception, AgentPerceptionConfig
    from explorevla_rl.world_model.checkpoint import save_agent_perception

    _stage1(tmp_path / "stage1")
    torch.manual_seed(2)
    seen = AgentPerception(AgentPerceptionConfig(image_hw=IMAGE_HW, channels=(4,), hidden=4))
    save_agent_perception(tmp_path / "perception", seen)
    config = _config(tmp_path, policy="residual", noise="kinematic", steps=2, checkpoint_every=0,
                     noise_settings={"explore_direction": False}, advantage_scale="batch", kl_coef=0.0,
                     perception_checkpoint=str(tmp_path / "perception"))
    trained = load_policy_model(_train(config)["checkpoint"])
    assert trained.head[0].in_features == schema.STATE_DIM + schema.PRIVILEGED_AGENTS_DIM
    image = torch.zeros(2, 2, 3, *IMAGE_HW, dtype=torch.uint8)
    state = torch.zeros(2, schema.STATE_DIM)
    torch.testing.assert_close(trained.perception(image, state), seen(image, state).detach())
    with pytest.raises(ValueError, match=r"trained with perception_checkpoint=.*a head without agent perc"):
        _train(config.replace(perception_checkpoint=None, resume=True, steps=3))
    with pytest.raises(FileNotFoundError, match=r"does not exist; train one \(`explorevla-rl train-perc"):
        _train(config.replace(perception_checkpoint=str(tmp_path / "missing"), out_dir=str(tmp_path / "r2")))
    with pytest.raises(ValueError, match="is read by the residual policy's head, but policy='lora'"):
        config.replace(policy="lora")
    longer = AgentPerception(AgentPerceptionConfig(image_hw=IMAGE_HW, frames=4, channels=(4,), hidden=4))
    save_agent_perception(tmp_path / "perception4", longer)
    with pytest.raises(ValueError, match=r"the scenes hold 2 camera frames each, the agent perception reads "
                                         r"the latest 4: generate the scenes with --past-frames 3"):
        _train(config.replace(perception_checkpoint=str(tmp_path / "perception4"),
                              out_dir=str(tmp_path / "r4")))


def test_your_own_actor_trains_with_the_loops_checkpoints_resume_and_metrics(tmp_path):
    own = dict(hold_coef=0.0, stage1_checkpoint=str(tmp_path / "none"))  # no stage-1 model at all
    straight, actor = _train_own(_config(tmp_path, out_dir=str(tmp_path / "straight"), steps=6, **own))
    history = straight["history"]
    assert [h["step"] for h in history] == [1, 2, 3, 4, 5, 6]
    assert history[-1]["policy/kl_ref"] > 0 and history[-1]["advantage/bonus_share"] == 0.0
    assert history[-1]["reward/total"] > history[0]["reward/total"]
    stored = _trainable(straight["checkpoint"])
    assert sorted(stored) == sorted(n for n, _ in actor.named_parameters())
    for name, value in actor.named_parameters():
        assert torch.equal(stored[name], value.detach()), name
    first, _ = _train_own(_config(tmp_path, out_dir=str(tmp_path / "killed"), steps=6, stop_after=3, **own))
    assert first["stopped_early"]
    resumed, _ = _train_own(_config(tmp_path, out_dir=str(tmp_path / "killed"), steps=6, resume=True, **own))
    assert [h["step"] for h in resumed["history"]] == [1, 2, 3, 4, 5, 6]
    for name, value in _trainable(resumed["checkpoint"]).items():
        assert torch.equal(value, stored[name]), name


@pytest.mark.parametrize("changes, with_reference, match", [
    (dict(noise="per_pose"), True, r"min_log_std=-2.0 floors the built-in model's std"),
    (dict(kl_coef=0.01, hold_coef=0.0), False,
     r"kl_coef=0.01 needs a reference policy: .* pass reference_actor="),
    (dict(), True, r"hold_coef=1.0 holds the mean .* is not a TrajectoryDistribution; set hold_coef=0"),
])
def test_your_own_actor_is_refused_with_settings_that_cannot_train_it(tmp_path, changes, with_reference,
                                                                          match):
    actor = _own_actor()
    reference = copy.deepcopy(actor) if with_reference else None
    with pytest.raises(ValueError, match=match):
        train_grpo(_config(tmp_path, **changes), scenes=_scenes(), reward=[progress_reward], eval_fn=_eval,
                   actor=actor, reference_actor=reference)
    with pytest.raises(ValueError, match="reference_actor= was given without actor="):
        train_grpo(_config(tmp_path), reference_actor=actor)


def test_resume_refuses_a_checkpoint_of_other_settings(tmp_path):
    _stage1(tmp_path / "stage1")
    _train(_config(tmp_path, steps=2))
    with pytest.raises(ValueError, match=r"written with group_size=4, this run has group_size=2"):
        _train(_config(tmp_path, steps=3, group_size=2, minibatch_size=4, resume=True))


_SCRIPT = textwrap.dedent('''
    import sys, torch
    sys.path.insert(0, {tests!r})
    from test_grpo import _config, _train
    import pathlib
    config = _config(pathlib.Path({tmp!r}), out_dir={out!r}, steps=6, checkpoint_every=1, resume=True)
    _train(config)
''')


@pytest.mark.slow
def test_sigkill_then_resume_matches_an_uninterrupted_run(tmp_path):
    _stage1(tmp_path / "stage1")
    straight = _train(_config(tmp_path, out_dir=str(tmp_path / "straight"), steps=6, checkpoint_every=1))
    out = tmp_path / "killed"
    script = _SCRIPT.format(tests=os.path.dirname(__file__), tmp=str(tmp_path), out=str(out))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env)
    ckpt = out / "checkpoints" / "last.pt"
    while proc.poll() is None:  # kill as soon as a mid-run checkpoint exists
        if ckpt.exists() and read_training_state(ckpt)["position"]["step"] >= 2:
            os.kill(proc.pid, signal.SIGKILL)
            break
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    subprocess.run([sys.executable, "-c", script], env=env, check=True)
    a, b = _trainable(straight["checkpoint"]), _trainable(ckpt)
    for name in a:
        assert torch.equal(a[name], b[name]), name


def _initial_trainable(config):
    """The trainable parameters a run starts from (built as the loop builds them)."""
    from explorevla_rl.training import builders
    from explorevla_rl.training.checkpoint import trainable_state_dict
    from explorevla_rl.training.seeding import seed_everything

    seed_everything(config.seed)
    model, _ = builders.build_model(config, torch.device("cpu"))
    return trainable_state_dict(model)


def _assert_unchanged_and_finite(summary, config):
    before, after = _initial_trainable(config), _trainable(summary["checkpoint"])
    assert before.keys() == after.keys()
    for name in before:
        assert bool(torch.isfinite(after[name]).all()), name
        assert torch.equal(before[name], after[name]), name


def test_a_nan_reward_term_skips_the_batch_with_a_warning(tmp_path):
    _stage1(tmp_path / "stage1")

    def broken(td, scenes):  # a reward term that fails on two rows of every batch
        out = torch.zeros(td.shape[0])
        out[[2, 5]] = float("nan")
        return out

    broken.name = "broken"
    config = _config(tmp_path, steps=2, checkpoint_every=0)
    expected = r"step 1: non-finite values in .*'broken'\) on 2 of 8 rows \(first rows \[2, 5\]\).*skipped"
    with pytest.warns(NonFiniteBatchWarning, match=expected):
        summary = train_grpo(config, scenes=_scenes(), reward=[progress_reward, broken], eval_fn=_eval)
    assert [h["train/skipped_batches"] for h in summary["history"]] == [1.0, 2.0]  # counted over the run
    assert [h["optim/skipped_updates"] for h in summary["history"]] == [0.0, 0.0]  # no update was tried
    _assert_unchanged_and_finite(summary, config)


def test_nan_model_output_is_caught_in_the_actions(tmp_path, monkeypatch):
    from explorevla_rl.training import builders

    _stage1(tmp_path / "stage1")
    build_model = builders.build_model

    def nan_model(config, device):  # the policy's mean trajectory is NaN on the last row of every call
        model, normalizer = build_model(config, device)
        plan = model.plan

        def broken_plan(image, state, command):
            loc, log_std = plan(image, state, command)
            return loc.index_fill(0, torch.tensor([loc.shape[0] - 1]), float("nan")), log_std

        model.plan = broken_plan
        return model, normalizer

    monkeypatch.setattr(builders, "build_model", nan_model)
    config = _config(tmp_path, steps=1, checkpoint_every=0)
    with pytest.warns(NonFiniteBatchWarning) as record:
        summary = _train(config)
    message = next(str(w.message) for w in record if issubclass(w.category, NonFiniteBatchWarning))
    # the blank scenes' observations are identical, so all 8 rows share one plan call (and its NaN row)
    assert message.startswith("step 1: non-finite values in 'action' on 8 of 8 rows "
                              "(first rows [0, 1, 2, 3, 4])")
    assert "'loc' on 8 of 8 rows" in message and "'action_log_prob' on 8 of 8 rows" in message
    assert summary["history"][0]["train/skipped_batches"] == 1.0
    monkeypatch.setattr(builders, "build_model", build_model)
    _assert_unchanged_and_finite(summary, config)


def test_non_finite_loss_outputs_skip_the_update(tmp_path, monkeypatch):
    from explorevla_rl.losses import GRPOLoss

    _stage1(tmp_path / "stage1")
    forward = GRPOLoss.forward

    def overflowing(self, td):  # a loss whose objective overflows on every minibatch
        out = forward(self, td)
        out["loss_objective"] = out["loss_objective"] * float("inf")
        return out

    monkeypatch.setattr(GRPOLoss, "forward", overflowing)
    config = _config(tmp_path, steps=2, checkpoint_every=0)
    with pytest.warns(NonFiniteBatchWarning, match=r"step 1: non-finite loss outputs in 'loss_objective'.*"
                                                   r"the update is skipped"):
        summary = _train(config)
    monkeypatch.setattr(GRPOLoss, "forward", forward)
    assert [h["optim/skipped_updates"] for h in summary["history"]] == [4.0, 4.0]  # 2 epochs x 2 minibatches
    assert [h["train/skipped_batches"] for h in summary["history"]] == [0.0, 0.0]
    _assert_unchanged_and_finite(summary, config)


def test_same_seed_same_history_and_parameters(tmp_path):
    _stage1(tmp_path / "stage1")
    runs = [_train(_config(tmp_path, out_dir=str(tmp_path / name), steps=3, checkpoint_every=0))
            for name in ("a", "b")]
    histories = [[{k: v for k, v in h.items() if not k.startswith("perf/")} for h in r["history"]]
                 for r in runs]
    assert histories[0] == histories[1]
    a, b = (_trainable(r["checkpoint"]) for r in runs)
    assert all(torch.equal(a[name], b[name]) for name in a)
    other = _train(_config(tmp_path, out_dir=str(tmp_path / "c"), steps=3, checkpoint_every=0, seed=1))
    assert other["history"][0]["reward/total"] != histories[0][0]["reward/total"]  # the seed matters


def test_evaluation_does_not_change_training(tmp_path):
    """Sampling noise and minibatch order come from per-step generators, not the global torch RNG."""
    _stage1(tmp_path / "stage1")

    def noisy_eval(actor, config):  # an evaluation that draws from the global RNG
        return {"pdms": float(torch.rand(()))}

    quiet = _train(_config(tmp_path, out_dir=str(tmp_path / "quiet"), steps=3, checkpoint_every=0))
    noisy = train_grpo(_config(tmp_path, out_dir=str(tmp_path / "noisy"), steps=3, checkpoint_every=0,
                               eval_every=1), scenes=_scenes(), reward=[progress_reward], eval_fn=noisy_eval)
    a, b = _trainable(quiet["checkpoint"]), _trainable(noisy["checkpoint"])
    assert all(torch.equal(a[name], b[name]) for name in a)


def test_a_missing_eval_split_fails_before_training(tmp_path):
    from explorevla_rl.scenes.dataset import write_dataset

    _stage1(tmp_path / "stage1")
    train = []
    for i in range(4):
        scene = Scene.blank(token=f"s{i}", image_hw=IMAGE_HW)
        scene.log_name = "log0"
        train.append(scene)
    scenes = write_dataset(tmp_path / "scenes", {"train": train})
    config = _config(tmp_path, scenes=str(scenes), eval_split="val", steps=1)
    with pytest.raises(ValueError, match=r"eval_split='val': the scene dataset .* only \['train'\]"):
        train_grpo(config, reward=[progress_reward])
    assert not config.checkpoint_path.exists()


def test_a_v2_pdm_reward_trains_without_skipped_batches(tmp_path):
    """EPDMS rewards are finite in a one-step env (no EC term), so no batch is skipped."""
    from explorevla_rl.rewards import PDMReward
    from explorevla_rl.scenes.synthetic import generate_scene

    _stage1(tmp_path / "stage1")
    scenes = stack_scenes([generate_scene(seed=i, road_type="straight", image_hw=IMAGE_HW) for i in range(2)])
    config = _config(tmp_path, steps=2, checkpoint_every=0, epochs=1, pdm_version="v2")
    history = train_grpo(config, scenes=scenes, reward=[PDMReward("v2")], eval_fn=_eval)["history"]
    assert [h["train/skipped_batches"] for h in history] == [0.0, 0.0]
    assert all(0.0 <= h["reward/epdms"] <= 1.0 for h in history), history[-1]


def test_the_loop_refuses_collected_rows_not_in_groups_of_group_size():
    from tensordict import TensorDict

    from explorevla_rl.training.grpo import _check_groups

    def rows(gid):
        return TensorDict(group_id=torch.tensor(gid), batch_size=[len(gid)])

    _check_groups(rows([4, 4, 9, 9]), 2)
    with pytest.raises(RuntimeError, match=r"in groups of 1 rows, the run's group_size is 2"):
        _check_groups(rows([0, 1, 0, 1]), 2)  # interleaved groups
    with pytest.raises(RuntimeError, match=r"not in whole adjacent groups of group_size=2.*runs of \[2, 4\]"):
        _check_groups(rows([0, 0, 1, 1, 1, 1]), 2)

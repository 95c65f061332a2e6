"""GRPOLoss: hand-computed values, keys, the first-step ratio, the adapters-off reference, gradients."""

import copy
import math

import pytest
import torch
from policies._tiny import TinyPlanner, tiny_observation
from tensordict import TensorDict

from explorevla_rl.losses import GRPOLoss
from explorevla_rl.policies import apply_lora, make_trajectory_actor, trainable_parameters

RATIOS = [0.5, 0.95, 1.05, 1.5]
ADVANTAGES = [1.0, -1.0, 2.0, -2.0]
REF_DIFFS = [0.0, 0.5, -0.5, 1.0]  # ref - new


def _sampled(actor, n=4, seed=0):
    td = actor(tiny_observation(n, seed=seed))
    return td.set("action_log_prob", td["action_log_prob"].detach())


def _hand_batch():
    """A batch whose ratios, advantages and reference log-probs are set by hand around the actor's."""
    actor = make_trajectory_actor(TinyPlanner())
    td = _sampled(actor)
    new = td["action_log_prob"]
    td["action_log_prob"] = new - torch.tensor(RATIOS).log()
    td["advantage"] = torch.tensor(ADVANTAGES)
    td["ref_action_log_prob"] = new + torch.tensor(REF_DIFFS)
    return actor, td


def test_hand_computed_values():
    actor, td = _hand_batch()
    out = GRPOLoss(actor, clip_epsilon=0.1, kl_coef=0.01)(td)
    assert not out["ess"].requires_grad and out["loss_objective"].requires_grad
    out = out.detach()
    gains = [min(r * a, min(max(r, 0.9), 1.1) * a) for r, a in zip(RATIOS, ADVANTAGES)]
    assert gains == pytest.approx([0.5, -0.95, 2.1, -3.0])
    assert float(out["loss_objective"]) == pytest.approx(-sum(gains) / 4, abs=1e-5)
    assert float(out["clip_fraction"]) == pytest.approx(0.5)
    assert float(out["ratio_mean"]) == pytest.approx(1.0, abs=1e-5)
    assert float(out["ratio_max"]) == pytest.approx(1.5, abs=1e-5)
    ess = sum(RATIOS) ** 2 / (4 * sum(r * r for r in RATIOS))
    assert float(out["ess"]) == pytest.approx(ess, abs=1e-5)
    assert float(out["kl_approx"]) == pytest.approx(-sum(math.log(r) for r in RATIOS) / 4, abs=1e-5)
    k3 = sum(math.exp(d) - d - 1 for d in REF_DIFFS) / 4
    assert float(out["kl_ref"]) == pytest.approx(k3, abs=1e-5)
    assert float(out["loss_kl"]) == pytest.approx(0.01 * k3, abs=1e-7)
    entropy = actor.get_dist(td.clone()).entropy().mean().detach()
    assert float(out["entropy"]) == pytest.approx(float(entropy), abs=1e-5)
    assert "loss_entropy" not in out


def test_clip_epsilon_high_and_entropy_term():
    actor, td = _hand_batch()
    out = GRPOLoss(actor, clip_epsilon=0.1, clip_epsilon_high=0.6, entropy_coef=0.5)(td).detach()
    gains = [min(r * a, min(max(r, 0.9), 1.6) * a) for r, a in zip(RATIOS, ADVANTAGES)]
    assert float(out["loss_objective"]) == pytest.approx(-sum(gains) / 4, abs=1e-5)
    assert float(out["clip_fraction"]) == pytest.approx(0.25)  # only 0.5 is outside [0.9, 1.6]
    assert float(out["loss_entropy"]) == pytest.approx(-0.5 * float(out["entropy"]), abs=1e-6)


def test_reduction_none_and_column_advantage():
    actor, td = _hand_batch()
    td["advantage"] = td["advantage"].unsqueeze(-1)  # [N, 1] is accepted
    out = GRPOLoss(actor, reduction="none")(td)
    assert out["loss_objective"].shape == (4,)
    assert out["loss_objective"].tolist() == pytest.approx([-0.5, 0.95, -2.1, 3.0], abs=1e-5)
    td["advantage"] = torch.zeros(4, 2)
    with pytest.raises(ValueError, match="'advantage' has shape"):
        GRPOLoss(actor)(td)


def test_set_keys_nested():
    actor, td = _hand_batch()
    expected = GRPOLoss(actor)(td.clone())
    moved = td.clone()
    moved[("sampling", "log_prob")] = moved.pop("action_log_prob")
    moved[("grpo", "adv")] = moved.pop("advantage")
    moved[("ref", "lp")] = moved.pop("ref_action_log_prob")
    moved[("traj", "sample")] = moved.pop("action")
    loss = GRPOLoss(actor)
    loss.set_keys(action_log_prob=("sampling", "log_prob"), advantage=("grpo", "adv"),
                  ref_action_log_prob=("ref", "lp"), action=("traj", "sample"))
    assert loss.tensor_keys.advantage == ("grpo", "adv")
    assert ("sampling", "log_prob") in loss.in_keys and "advantage" not in loss.in_keys
    out = loss(moved)
    for key in ("loss_objective", "loss_kl", "clip_fraction", "ess"):
        assert torch.equal(out[key], expected[key]), key
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(reward="r")
    loss.set_keys(advantage=None)  # back to the default
    assert loss.tensor_keys.advantage == "advantage"


def test_first_step_ratio_exactly_one_with_lora():
    model = apply_lora(TinyPlanner(), rank=4, dropout=0.0)
    actor = make_trajectory_actor(model)
    td = _sampled(actor, n=6)
    td["advantage"] = torch.randn(6)
    out = GRPOLoss(actor)(td).detach()  # reference computed with the adapters disabled
    assert float(out["ratio_mean"]) == 1.0 and float(out["ratio_max"]) == 1.0
    assert float(out["clip_fraction"]) == 0.0 and float(out["ess"]) == pytest.approx(1.0)
    assert float(out["kl_ref"]) == 0.0 and float(out["loss_kl"]) == 0.0
    new_lp = actor.get_dist(td.clone()).log_prob(td["action"])
    assert torch.equal(new_lp, td["action_log_prob"])


def test_reference_adapters_off_equals_base_model_before_and_after_update():
    base = TinyPlanner()
    base_actor = make_trajectory_actor(copy.deepcopy(base))  # test-only copy of the stage-1 model
    model = apply_lora(base, rank=4)
    actor = make_trajectory_actor(model)
    td = _sampled(actor, n=6)
    td["advantage"] = torch.linspace(-1, 1, 6)
    loss = GRPOLoss(actor, kl_coef=0.1)
    base_lp = base_actor.get_dist(td.clone()).log_prob(td["action"])
    assert torch.equal(loss.reference_log_prob(td), base_lp)
    opt = torch.optim.Adam(trainable_parameters(actor), lr=1e-2)
    for _ in range(3):
        out = loss(td)
        (out["loss_objective"] + out["loss_kl"]).backward()
        opt.step()
        opt.zero_grad()
    assert torch.equal(loss.reference_log_prob(td), base_lp)  # the reference does not move
    new_lp = actor.get_dist(td.clone()).log_prob(td["action"])
    assert not torch.allclose(new_lp, base_lp)
    out = loss(td)
    assert float(out["kl_ref"]) > 0 and float(out["ratio_mean"]) != 1.0
    # the precomputed key gives the same loss as the in-loss reference
    with_key = td.clone().set("ref_action_log_prob", loss.reference_log_prob(td))
    assert torch.allclose(loss(with_key)["loss_kl"], out["loss_kl"])


def test_add_reference_stores_what_the_loss_reads_and_changes_no_value():
    base = TinyPlanner()
    actor = make_trajectory_actor(apply_lora(base, rank=4))
    with torch.no_grad():
        for p in trainable_parameters(actor):
            p.add_(0.05 * torch.randn_like(p, generator=torch.Generator().manual_seed(0)))
    td = _sampled(actor, n=6)
    td["advantage"] = torch.linspace(-1, 1, 6)
    cases = {"k3": ({"kl_coef": 0.1}, {"ref_action_log_prob"}),
             "analytic": ({"kl_coef": 0.1, "kl_estimator": "analytic"}, {"ref_params"}),
             "hold": ({"kl_coef": 0.0, "hold_coef": 1.0}, {"ref_params"}),
             "k2 + hold": ({"kl_coef": 0.1, "kl_estimator": "k2", "hold_coef": 1.0},
                           {"ref_params", "ref_action_log_prob"}),
             "none": ({"kl_coef": 0.0}, set())}
    for name, (kwargs, added) in cases.items():
        loss = GRPOLoss(actor, **kwargs)
        stored = loss.add_reference(td.clone())
        assert set(stored.keys()) - set(td.keys()) == added, name
        plain, precomputed = loss(td.clone()), loss(stored)
        for key in ("loss_objective", "loss_kl", "loss_hold"):
            if key in plain:
                torch.testing.assert_close(precomputed[key], plain[key], msg=f"{name}: {key}")


def test_gradients_only_on_trainable_parameters():
    model = apply_lora(TinyPlanner(), rank=4)
    actor = make_trajectory_actor(model)
    td = _sampled(actor)
    td["advantage"] = torch.tensor([1.0, -1.0, 0.5, -0.5])
    td["action_log_prob"] = td["action_log_prob"] - 0.01  # ratios inside the clip range
    out = GRPOLoss(actor, kl_coef=0.1, entropy_coef=0.1)(td)
    (out["loss_objective"] + out["loss_kl"] + out["loss_entropy"]).backward()
    trained = {n for n, p in model.named_parameters() if p.grad is not None}
    assert trained == {n for n, p in model.named_parameters() if p.requires_grad}
    assert trained and all(".lora_" in n or ".modules_to_save." in n for n in trained)


def test_analytic_kl():
    base = TinyPlanner()
    reference = make_trajectory_actor(copy.deepcopy(base))
    actor = make_trajectory_actor(apply_lora(base, rank=4))
    td = _sampled(actor)
    td["advantage"] = torch.ones(4)
    adapters_loss = GRPOLoss(actor, kl_estimator="analytic")
    assert float(adapters_loss(td)["kl_ref"]) == 0.0
    with torch.no_grad():
        for p in trainable_parameters(actor):
            p.add_(0.05 * torch.randn_like(p))
    new, ref = actor.get_dist(td.clone()), reference.get_dist(td.clone())
    expected = torch.distributions.kl_divergence(new, ref).mean().detach()
    for loss in (adapters_loss, GRPOLoss(actor, kl_estimator="analytic", reference_actor=reference)):
        assert float(loss(td)["kl_ref"]) == pytest.approx(float(expected), rel=1e-4)
    # the analytic KL ignores a precomputed reference log-prob
    td["ref_action_log_prob"] = torch.zeros(4)
    assert float(adapters_loss(td)["kl_ref"]) == pytest.approx(float(expected), rel=1e-4)


def test_no_kl_skips_reference():
    actor = make_trajectory_actor(TinyPlanner())  # no adapters, no reference: fine without KL
    td = _sampled(actor)
    td["advantage"] = torch.ones(4)
    loss = GRPOLoss(actor, kl_coef=0.0)
    out = loss(td)
    assert float(out["loss_kl"]) == 0.0 and "kl_ref" not in out and "kl_ref" not in loss.out_keys
    loss.kl_coef = 0.5  # a schedule may change the coefficient; the declared outputs follow
    assert "kl_ref" in loss.out_keys


def test_missing_reference_and_bad_arguments():
    actor = make_trajectory_actor(TinyPlanner())
    td = _sampled(actor)
    td["advantage"] = torch.ones(4)
    with pytest.raises(ValueError, match="no reference policy"):
        GRPOLoss(actor)(td)
    with pytest.raises(ValueError, match="kl_estimator='analytic' needs a reference"):
        GRPOLoss(actor, kl_estimator="analytic")
    with pytest.raises(ValueError, match="kl_estimator must be one of"):
        GRPOLoss(actor, kl_estimator="k4")
    with pytest.raises(ValueError, match="clip_epsilon must be"):
        GRPOLoss(actor, clip_epsilon=1.5)
    for name in ("kl_coef", "entropy_coef", "clip_epsilon", "clip_epsilon_high"):  # NaN passed `< 0` checks
        with pytest.raises(ValueError, match=rf"{name} must .*\(a finite number\), got nan"):
            GRPOLoss(actor, **{name: math.nan})
    with pytest.raises(TypeError, match="ProbabilisticActor"):
        GRPOLoss(torch.nn.Linear(2, 2))
    with pytest.raises(KeyError, match=r"lacks the keys \[\(.*observation.*image"):
        GRPOLoss(actor, kl_coef=0.0)(TensorDict({"advantage": torch.ones(4)}, batch_size=[4]))
    with pytest.raises(KeyError, match=r"lacks the keys \[.*advantage.*\] "):
        GRPOLoss(actor, kl_coef=0.0)(td.exclude("advantage"))


def test_loss_on_collector_shaped_batch():
    actor = make_trajectory_actor(apply_lora(TinyPlanner(), rank=2))
    td = _sampled(actor, n=6).reshape(3, 2)  # a collector's [B, T] batch
    td["advantage"] = torch.randn(3, 2, 1)
    out = GRPOLoss(actor)(td)
    assert float(out["ratio_mean"]) == 1.0 and out["loss_objective"].shape == ()


def test_without_kl_matches_torchrl_clip_ppo():
    """With kl_coef=0 and a precomputed advantage the objective is PPO's: compare with TorchRL's own."""
    from torchrl.objectives import ClipPPOLoss

    actor = make_trajectory_actor(TinyPlanner())
    with torch.no_grad():
        td = actor(tiny_observation(8))
    td["action_log_prob"] = td["action_log_prob"] + 0.3 * torch.randn(8)
    td["advantage"] = torch.randn(8, 1)
    ppo = ClipPPOLoss(actor, None, clip_epsilon=0.1, entropy_bonus=False, functional=False)(td.clone())
    ours = GRPOLoss(actor, kl_coef=0.0)(td.clone())
    assert 0 < float(ours["clip_fraction"]) < 1
    for theirs, mine in [("loss_objective", "loss_objective"), ("clip_fraction", "clip_fraction"),
                         ("ESS", "ess"), ("kl_approx", "kl_approx"), ("mean_ratio", "ratio_mean")]:
        assert torch.allclose(ppo[theirs].detach(), ours[mine].detach(), atol=1e-6), mine


def test_grpo_updates_move_the_policy_towards_higher_reward():
    """End to end on a toy bandit: sampling, group advantages, GRPO updates raise the reward."""
    from torch import nn

    from explorevla_rl.losses import GroupRelativeAdvantage

    class Bias(nn.Module):
        def __init__(self):
            super().__init__()
            self.loc = nn.Parameter(torch.zeros(8, 3))

        def plan(self, image, state, command):
            n = state.shape[0]
            return self.loc.expand(n, -1, -1), torch.full((n, 8, 3), -1.0)

    target = torch.ones(8, 3)
    planner = Bias()
    actor = make_trajectory_actor(planner)
    loss = GRPOLoss(actor, kl_coef=0.0, clip_epsilon=0.2)
    advantage = GroupRelativeAdvantage(scale="group")
    opt = torch.optim.Adam(planner.parameters(), lr=0.05)
    start = float((planner.loc.detach() - target).pow(2).mean())
    for _ in range(30):
        with torch.no_grad():
            td = actor(tiny_observation(32))
        td[("next", "reward")] = -(td["action"] - target).pow(2).mean(dim=(-1, -2)).unsqueeze(-1)
        td["group_id"] = torch.arange(4).repeat_interleave(8)
        td = advantage(td)
        for _ in range(2):  # two epochs on the batch: the second one has ratios != 1
            out = loss(td)
            opt.zero_grad()
            out["loss_objective"].backward()
            opt.step()
    assert float((planner.loc.detach() - target).pow(2).mean()) < 0.2 * start


@pytest.mark.parametrize("estimator", ["k1", "k2", "k3"])
def test_sample_kl_estimators_have_the_documented_gradients(estimator):
    """On-policy samples: k1's gradient averages to 0, k2's to grad KL(pi || ref), k3's to grad
    KL(ref || pi)."""
    torch.manual_seed(0)
    n = 200_000
    loc = torch.zeros(n, 1, requires_grad=True)
    scale = torch.full((n, 1), 1.0)
    ref_loc, ref_scale = torch.full((n, 1), 0.3), torch.full((n, 1), 0.6)
    pi = torch.distributions.Normal(loc, scale)
    ref = torch.distributions.Normal(ref_loc, ref_scale)
    action = pi.sample()
    new_lp, ref_lp = pi.log_prob(action).sum(-1), ref.log_prob(action).sum(-1)
    from explorevla_rl.losses import functional as F

    F.kl_estimate(estimator, ref_lp, new_lp).mean().backward()
    grad = float(loc.grad.sum())
    forward = (0.0 - 0.3) / 0.6**2  # d/dm KL(N(m, 1) || N(0.3, 0.6)) at m = 0
    reverse = (0.0 - 0.3) / 1.0**2  # d/dm KL(N(0.3, 0.6) || N(m, 1)) at m = 0
    expected = {"k1": 0.0, "k2": forward, "k3": reverse}[estimator]
    assert grad == pytest.approx(expected, abs=0.03)


def test_hold_and_behaviour_cloning_terms():
    from explorevla_rl.policies.noise import TimeBasisNoise

    model = TinyPlanner()
    apply_lora(model, rank=2, alpha=4)
    noise = TimeBasisNoise(degree=1, x_std_m=(1.0,), y_std_m=(1.0,), heading="held")
    actor = make_trajectory_actor(model, noise=noise)
    td = _sampled(actor)
    td["advantage"] = torch.zeros(4)
    td["expert", "action"] = torch.ones(4, 8, 3)
    td["expert", "valid"] = torch.tensor([True, True, False, True])
    scale = torch.tensor([20.0, 5.0, 0.5])
    loss = GRPOLoss(actor, kl_coef=0.0, hold_coef=2.0, bc_coef=0.5, bc_scale=scale)
    out = loss(td)
    assert float(out["loss_hold"].detach()) == 0.0  # adapters fresh: the mean is the reference's
    mean = actor.get_dist(td.clone()).mean.detach()
    bc = ((mean - 1.0).abs() / scale).flatten(1).mean(-1)[[0, 1, 3]].mean()
    assert float(out["loss_bc"].detach()) == pytest.approx(0.5 * float(bc), rel=1e-5)
    assert float(out["bc_error"]) == pytest.approx(float(bc), rel=1e-5)
    # push the reference (adapters off) away by a pose-4 bump the linear basis cannot make
    with torch.no_grad():
        ref_params = loss.reference_params(td)
        ref_params["loc"][:, 3, 0] -= 1.0
    td["ref_params"] = ref_params
    held = noise.hold_residual(mean, ref_params["loc"]).pow(2).flatten(1).sum(-1)
    out = loss(td)
    assert float(held.min()) > 0.5
    assert float(out["loss_hold"].detach()) == pytest.approx(2.0 * float(held.mean()), rel=1e-5)
    assert float(out["hold_m"]) == pytest.approx(float(held.mean().sqrt()), rel=1e-5)
    out["loss_hold"].backward()  # the hold term trains the adapters
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in trainable_parameters(model))
    with pytest.raises(KeyError, match="behaviour-cloning term"):
        loss(td.exclude(("expert", "action")))
    with pytest.raises(ValueError, match=r"hold_coef must be >= 0(\.0)? \(a finite number\), got nan"):
        GRPOLoss(actor, hold_coef=float("nan"))

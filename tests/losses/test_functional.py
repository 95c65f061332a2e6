"""Pure GRPO maths against hand-computed values and naive references."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from explorevla_rl.losses import functional as F


def test_log_ratio_detaches_old():
    new = torch.tensor([0.3, -1.0], requires_grad=True)
    old = torch.tensor([0.1, -0.5], requires_grad=True)
    lw = F.log_ratio(new, old)
    lw.sum().backward()
    assert torch.allclose(lw, torch.tensor([0.2, -0.5]))
    assert old.grad is None and torch.equal(new.grad, torch.ones(2))


def test_clipped_surrogate_hand_values():
    ratio = torch.tensor([0.5, 0.95, 1.05, 1.5, 1.15])
    adv = torch.tensor([1.0, -1.0, 2.0, -2.0, 1.0])
    log_w = ratio.log().requires_grad_(True)
    gain, clipped = F.clipped_surrogate(log_w, adv, eps_low=0.1, eps_high=0.1)
    # min(r A, clip(r, 0.9, 1.1) A) row by row
    expected = torch.tensor([min(0.5, 0.9), -0.95, 2.1, min(-3.0, -2.2), min(1.15, 1.1)])
    assert torch.allclose(gain, expected, atol=1e-6)
    assert clipped.tolist() == [True, False, False, True, True]
    # gradient d gain / d log_w = r A where the unclipped term is active, else 0
    gain.sum().backward()
    assert torch.allclose(log_w.grad, torch.tensor([0.5, -0.95, 2.1, -3.0, 0.0]), atol=1e-6)


def test_clipped_surrogate_asymmetric_bounds():
    log_w = torch.tensor([1.15, 0.85]).log()
    gain, clipped = F.clipped_surrogate(log_w, torch.tensor([1.0, -1.0]), eps_low=0.1, eps_high=0.2)
    assert clipped.tolist() == [False, True]
    assert torch.allclose(gain, torch.tensor([1.15, -0.9]), atol=1e-6)


@pytest.mark.parametrize(("eps_low", "eps_high", "match"), [(1.0, 0.1, "eps_low"), (0.1, -0.1, "eps_high")])
def test_clipped_surrogate_bad_eps(eps_low, eps_high, match):
    with pytest.raises(ValueError, match=match):
        F.clipped_surrogate(torch.zeros(2), torch.zeros(2), eps_low=eps_low, eps_high=eps_high)


def test_k3_hand_values():
    new = torch.tensor([0.0, -1.0, 2.0, 0.5])
    d = torch.tensor([0.0, 0.5, -0.5, 1.0])
    kl = F.k3_kl(new + d, new)
    expected = torch.tensor([math.exp(x) - x - 1 for x in d.tolist()])
    assert torch.allclose(kl, expected, atol=1e-6)
    assert kl[0] == 0.0 and (kl >= 0).all()


def test_k3_and_surrogate_stay_finite_past_float32_exp_overflow():
    # a sharp Gaussian whose log-prob moved by 100-1000 nats: exp(100) is inf in float32
    d = torch.tensor([100.0, 1000.0, 19.0, -100.0], requires_grad=True)
    kl = F.k3_kl(d, torch.zeros(4))
    k = F.MAX_LOG_DIFF
    expected = [math.exp(k) * (1 + x - k) - x - 1 for x in (100.0, 1000.0)] + [math.exp(19.0) - 20.0, 99.0]
    assert torch.allclose(kl.double(), torch.tensor(expected, dtype=torch.float64), rtol=1e-6)
    kl.sum().backward()
    grad = d.grad
    assert torch.isfinite(grad).all()
    # the gradient keeps the sign of exp(d) - 1: it still pulls the policy back to the reference
    assert torch.allclose(grad.double(), torch.tensor([math.expm1(k), math.expm1(k), math.expm1(19.0), -1.0],
                                                      dtype=torch.float64), rtol=1e-6)

    log_w = torch.tensor([200.0, 200.0, -200.0, 0.05], requires_grad=True)
    adv = torch.tensor([-1.0, 1.0, 1.0, 0.0])
    gain, clipped = F.clipped_surrogate(log_w, adv, eps_low=0.1, eps_high=0.1)
    assert torch.allclose(gain, torch.tensor([-math.exp(k), 1.1, 0.0, 0.0]), rtol=1e-6)
    assert clipped.tolist() == [True, True, True, False]
    gain.sum().backward()
    assert torch.isfinite(log_w.grad).all() and (log_w.grad == 0).all()


def test_gaussian_kl_matches_torch_and_monte_carlo():
    g = torch.Generator().manual_seed(1)
    loc_p, loc_q = torch.randn(3, 8, 3, generator=g), torch.randn(3, 8, 3, generator=g)
    scale_p = torch.rand(3, 8, 3, generator=g) + 0.5
    scale_q = torch.rand(3, 8, 3, generator=g) + 0.5
    kl = F.gaussian_kl(loc_p, scale_p, loc_q, scale_q, event_dims=2)
    p = torch.distributions.Independent(torch.distributions.Normal(loc_p, scale_p), 2)
    q = torch.distributions.Independent(torch.distributions.Normal(loc_q, scale_q), 2)
    assert kl.shape == (3,)
    assert torch.allclose(kl, torch.distributions.kl_divergence(p, q), rtol=1e-5)
    x = p.sample((40_000,))  # [S, 3, 8, 3]
    mc = (p.log_prob(x) - q.log_prob(x)).mean(0)
    assert torch.allclose(mc, kl, rtol=0.05)
    assert torch.equal(F.gaussian_kl(loc_p, scale_p, loc_p, scale_p), torch.zeros(3))


def test_gaussian_kl_bad_event_dims():
    with pytest.raises(ValueError, match="event_dims"):
        F.gaussian_kl(torch.zeros(2), torch.ones(2), torch.zeros(2), torch.ones(2), event_dims=3)


def test_ess_hand_values():
    assert float(F.effective_sample_size(torch.zeros(5))) == pytest.approx(1.0)
    w = torch.tensor([1.0, 3.0])
    assert float(F.effective_sample_size(w.log())) == pytest.approx(16 / (2 * 10))
    assert float(F.effective_sample_size(w.log().view(2, 1))) == pytest.approx(0.8)
    with pytest.raises(ValueError, match="empty"):
        F.effective_sample_size(torch.zeros(0))


REWARDS = torch.tensor([1.0, 2.0, 3.0, 5.0, 5.0, 0.0, 4.0, 2.0])
GROUPS = torch.tensor([3, 3, 3, 8, 8, 1, 1, 6])  # groups: {1,2,3}, {5,5} (zero var), {0,4}, {2} (single)


def test_group_advantages_hand_values_all_scales():
    # group {1,2,3}: mean 2, unbiased std 1; group {0,4}: mean 2, std sqrt(8)
    none = F.group_advantages(REWARDS, GROUPS, scale="none")
    assert torch.allclose(none.advantage, torch.tensor([-1.0, 0.0, 1.0, 0.0, 0.0, -2.0, 2.0, 0.0]))
    group = F.group_advantages(REWARDS, GROUPS, scale="group", eps=0.0)
    s = math.sqrt(8.0)
    assert torch.allclose(group.advantage, torch.tensor([-1.0, 0.0, 1.0, 0.0, 0.0, -2 / s, 2 / s, 0.0]))
    eps = 0.5
    group_eps = F.group_advantages(REWARDS, GROUPS, scale="group", eps=eps)
    expected = [-1 / 1.5, 0.0, 1 / 1.5, 0.0, 0.0, -2 / (s + eps), 2 / (s + eps), 0.0]
    assert torch.allclose(group_eps.advantage, torch.tensor(expected))
    batch_std = float(REWARDS.std())
    batch = F.group_advantages(REWARDS, GROUPS, scale="batch", eps=1e-6)
    assert torch.allclose(batch.advantage, none.advantage / (batch_std + 1e-6))


def test_group_advantages_zero_variance_counted_and_exactly_zero():
    rewards = torch.tensor([0.1, 0.1, 0.1, 0.7, 0.3, 0.3])
    out = F.group_advantages(rewards, torch.tensor([0, 0, 0, 1, 2, 2]), scale="group")
    assert out.zero_variance.tolist() == [True, True, True, True, True, True]
    assert int(out.num_zero_variance_groups) == 3 and int(out.num_groups) == 3
    assert torch.equal(out.advantage, torch.zeros(6))
    for scale in F.ADVANTAGE_SCALES:
        got = F.group_advantages(REWARDS, GROUPS, scale=scale)
        assert got.zero_variance.tolist() == [False, False, False, True, True, False, False, True]
        assert int(got.num_zero_variance_groups) == 2  # the {5, 5} group and the single-row group
        assert torch.equal(got.advantage[got.zero_variance], torch.zeros(3))


def test_group_advantages_accepts_column_rewards():
    a = F.group_advantages(REWARDS.unsqueeze(-1), GROUPS).advantage
    assert torch.equal(a, F.group_advantages(REWARDS, GROUPS).advantage)


@pytest.mark.parametrize(("rewards", "groups", "kwargs", "match"), [
    (torch.zeros(3), torch.zeros(4, dtype=torch.long), {}, "rewards has shape"),
    (torch.zeros(4), torch.zeros(4), {}, "integer"),
    (torch.zeros(4), torch.zeros(2, 2, dtype=torch.long), {}, "group_ids must have shape"),
    (torch.zeros(4), torch.zeros(4, dtype=torch.long), {"scale": "std"}, "scale must be one of"),
])
def test_group_advantages_bad_input(rewards, groups, kwargs, match):
    with pytest.raises(ValueError, match=match):
        F.group_advantages(rewards, groups, **kwargs)


def _naive(rewards, groups, scale, eps):
    out = torch.zeros_like(rewards)
    batch_std = rewards.std() if rewards.numel() > 1 else torch.tensor(0.0)
    for g in groups.unique():
        m = groups == g
        r = rewards[m]
        if bool((r == r[0]).all()):
            continue
        denom = {"group": r.std() + eps, "batch": batch_std + eps, "none": torch.tensor(1.0)}[scale]
        out[m] = (r - r.mean()) / denom
    return out


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 4), st.sampled_from([0.0, 0.25, 0.5, 1.0, 1.5])), min_size=1,
                max_size=24),
       st.sampled_from(F.ADVANTAGE_SCALES))
def test_group_advantages_matches_naive_loop(rows, scale):
    groups = torch.tensor([g for g, _ in rows])
    rewards = torch.tensor([r for _, r in rows])
    got = F.group_advantages(rewards, groups, scale=scale, eps=1e-6).advantage
    assert torch.allclose(got, _naive(rewards, groups, scale, 1e-6), atol=1e-5)

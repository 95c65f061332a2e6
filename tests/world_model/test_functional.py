import math

import pytest
import torch

from explorevla_rl.world_model import functional as WF


def test_uniform_entropy_is_log_k():
    for K in (2, 256, 8192):
        assert torch.allclose(WF.categorical_entropy(torch.full((3, K), 1.7)), torch.full((3,), math.log(K)))


def test_one_hot_entropy_is_zero_and_known_value():
    logits = torch.full((1, 16), -1e4)
    logits[0, 3] = 0.0
    assert float(WF.categorical_entropy(logits)) < 1e-6
    p = torch.tensor([0.5, 0.25, 0.25])
    expected = -(p * p.log()).sum()
    assert torch.allclose(WF.categorical_entropy(p.log()), expected)


def test_cosine_schedule():
    t = torch.tensor([0.0, 0.5, 1.0])
    assert torch.allclose(WF.cosine_mask_ratio(t), torch.tensor([1.0, math.cos(math.pi / 4), 0.0]), atol=1e-7)


def test_random_mask_counts():
    g = torch.Generator().manual_seed(0)
    mask = WF.random_token_mask(3, 10, ratio=torch.tensor([0.0, 0.35, 1.0]), generator=g)
    assert mask.sum(-1).tolist() == [1, 4, 10]  # at least one, round(3.5)=4, all


def test_masked_token_loss_only_masked_positions():
    logits = torch.randn(2, 4, 5)
    targets = torch.randint(0, 5, (2, 4))
    mask = torch.tensor([[True, False, False, False], [False, False, True, True]])
    ce = torch.nn.functional.cross_entropy(logits[mask], targets[mask])
    assert torch.allclose(WF.masked_token_loss(logits, targets, mask), ce)


def test_weighted_masked_token_loss_is_the_weighted_mean_of_the_masked_positions():
    logits = torch.randn(1, 3, 5)
    targets = torch.tensor([[0, 1, 2]])
    mask = torch.tensor([[True, True, False]])
    weight = torch.tensor([[1.0, 3.0, 100.0]])  # the unmasked position's weight does not count
    ce = torch.nn.functional.cross_entropy(logits[0], targets[0], reduction="none")
    expected = (ce[0] + 3 * ce[1]) / 4
    torch.testing.assert_close(WF.masked_token_loss(logits, targets, mask, weight), expected)
    torch.testing.assert_close(WF.masked_token_loss(logits, targets, mask, torch.ones(1, 3)),
                               WF.masked_token_loss(logits, targets, mask))


def test_gaussian_nll_matches_torch():
    loc, log_std, x = torch.randn(4, 8, 3), torch.randn(4, 8, 3) * 0.3, torch.randn(4, 8, 3)
    ref = -torch.distributions.Normal(loc, log_std.exp()).log_prob(x).mean()
    assert torch.allclose(WF.gaussian_nll(loc, log_std, x), ref, atol=1e-6)


def test_depth_normalization_round_trip():
    d = torch.tensor([1.0, 5.0, 80.0, 200.0])
    u = WF.log_normalize_depth(d, depth_min_m=1.0, depth_max_m=80.0)
    assert torch.allclose(u[[0, 2]], torch.tensor([-1.0, 1.0]))
    back = WF.log_unnormalize_depth(u, depth_min_m=1.0, depth_max_m=80.0)
    assert torch.allclose(back, torch.tensor([1.0, 5.0, 80.0, 80.0]), rtol=1e-5)


def test_psnr_of_a_known_error():
    target = torch.zeros(2, 3, 4, 4)
    pred = target.clone()
    pred[0] += 0.1  # MSE 0.01 -> 20 dB
    psnr = WF.psnr_db(pred, target)
    assert torch.allclose(psnr, torch.tensor([20.0, 100.0]))  # the second: MSE floored at 1e-10


def test_image_mse_by_hand_over_the_last_three_dimensions():
    target = torch.zeros(2, 5, 3, 4, 4)  # [B, C, 3, H, W]
    pred = target.clone()
    pred[1, 2, 0] = 0.3  # one channel of one image: MSE 0.09 / 3
    mse = WF.image_mse(pred, target)
    assert mse.shape == (2, 5)
    assert torch.allclose(mse[1, 2], torch.tensor(0.03))
    assert float(mse.sum()) == pytest.approx(0.03)
    assert torch.equal(WF.image_mse(pred, target[:, :1]), mse)  # the target broadcasts over C


def test_agent_error_sums_by_hand():
    target = torch.zeros(1, 1, 2, 2)
    target[0, 0, 0, 0] = 1.0  # the agent pixel
    background = torch.zeros(1, 1, 2, 2)  # the agent painted with the road
    mask = torch.tensor([[[True, False], [False, False]]])
    err, ref = WF.agent_error_sums(torch.full((1, 1, 2, 2), 0.25), target, background, mask)
    assert (float(err), float(ref)) == (0.75, 1.0)
    vanished, _ = WF.agent_error_sums(background, target, background, mask)
    assert float(vanished / ref) == 1.0
    depth_err, _ = WF.agent_error_sums(target[:, 0], target[:, 0], background[:, 0], mask)  # [N, H, W]
    assert float(depth_err) == 0.0


def test_edge_map_marks_both_sides_of_an_edge_and_nothing_flat():
    image = torch.full((1, 3, 4, 6), -1.0)
    image[:, 1, :, 2] = 1.0  # a one-pixel vertical line in one channel: a step of 2
    edges = WF.edge_map(image)
    assert edges.shape == (1, 1, 4, 6)
    expected = torch.zeros(4, 6)
    expected[:, 1:4] = 1.0  # the line and both neighbours
    torch.testing.assert_close(edges[0, 0], expected)
    assert float(WF.edge_map(torch.full((2, 1, 3, 3), 0.3)).abs().max()) == 0.0
    step = torch.zeros(1, 1, 3, 3)
    step[..., 2:, :] = 0.5  # a horizontal step of 0.5 between rows 1 and 2
    torch.testing.assert_close(WF.edge_map(step)[0, 0], torch.tensor([[0.0] * 3, [0.25] * 3, [0.25] * 3]))

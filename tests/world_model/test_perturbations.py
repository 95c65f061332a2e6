import math

import torch

from explorevla_rl.world_model.perturbations import (
    direction_change,
    l2_error,
    sample_direction_angles,
    sample_speed_factors,
    speed_change,
)


def _arc(radius=30.0, step=4.0):
    s = torch.arange(1, 9, dtype=torch.float64) * step
    a = s / radius
    return torch.stack([radius * torch.sin(a), radius * (1 - torch.cos(a)), a], -1)  # [8, 3] left curve


def test_speed_change_identity_and_same_path():
    traj = _arc()
    assert torch.allclose(speed_change(traj, torch.tensor(1.0, dtype=torch.float64)), traj)
    slow = speed_change(traj, torch.tensor(0.5, dtype=torch.float64))
    # the slower trajectory reaches pose k at index 2k-1 (up to the chord approximation)
    assert torch.allclose(slow[1], traj[0], atol=1e-9) and torch.allclose(slow[3], traj[1], atol=1e-9)
    fast = speed_change(traj, torch.tensor(1.5, dtype=torch.float64))
    assert (fast[:, 0].diff() > 0).all()  # still moving forward, extended beyond the last pose


def test_speed_change_stationary_is_finite():
    out = speed_change(torch.zeros(8, 3, dtype=torch.float64), torch.tensor(2.0, dtype=torch.float64))
    assert torch.isfinite(out).all() and torch.allclose(out, torch.zeros(8, 3, dtype=torch.float64))


def test_direction_change_rotation_and_l2():
    straight = torch.stack([torch.arange(1, 9.0) * 5, torch.zeros(8), torch.zeros(8)], -1)
    angle = torch.tensor(0.1)
    turned = direction_change(straight, angle)
    expected_l2 = (2 * straight[:, 0] * math.sin(0.05)).mean()
    assert torch.allclose(l2_error(turned, straight), expected_l2, atol=1e-5)
    assert torch.allclose(turned[:, 2], torch.full((8,), 0.1))
    assert torch.allclose(turned[:, :2].norm(dim=-1), straight[:, 0])


def test_samplers_ranges():
    g = torch.Generator().manual_seed(0)
    f = sample_speed_factors((1000,), low=0.3, high=0.6, generator=g)
    d = (f - 1).abs()
    assert (d >= 0.3).all() and (d <= 0.6).all() and (f < 1).any() and (f > 1).any()
    a = sample_direction_angles((1000,), low_rad=0.1, high_rad=0.2, generator=g)
    assert (a.abs() >= 0.1).all() and (a.abs() <= 0.2).all() and (a < 0).any() and (a > 0).any()


def test_lateral_shift_moves_every_pose_sideways_and_keeps_headings():
    from explorevla_rl.world_model.perturbations import lateral_shift

    traj = _arc()[None].expand(2, 8, 3)
    out = lateral_shift(traj, torch.tensor([1.5, -2.0], dtype=torch.float64))
    assert torch.equal(out[..., [0, 2]], traj[..., [0, 2]])
    assert torch.allclose(out[..., 1] - traj[..., 1], torch.tensor([[1.5], [-2.0]], dtype=torch.float64))
    assert torch.allclose(l2_error(out, traj), torch.tensor([1.5, 2.0], dtype=torch.float64))


def test_counterfactuals_with_lateral_shifts_keep_headings_and_stay_in_range():
    from explorevla_rl.world_model.counterfactuals import counterfactual_trajectories

    expert = torch.stack([torch.arange(1, 9.0) * 3, torch.zeros(8), torch.zeros(8)], -1)[None]
    cf = counterfactual_trajectories(expert, per_scene=50, max_shift_m=2.0, speed_range=(1.0, 1.0),
                                     generator=torch.Generator().manual_seed(0))
    offset = cf[0, :, :, 1]  # [50, 8]: one offset per counterfactual, the same at every pose
    assert torch.allclose(offset, offset[:, :1].expand(-1, 8))
    assert offset.abs().max() <= 2.0 and offset.min() < -1.0 and offset.max() > 1.0
    assert torch.allclose(cf[0, :, :, 0], expert[0, :, 0].expand(50, 8)) and (cf[..., 2] == 0).all()

"""Ego-frame trajectories -> 41 global reference states, against NAVSIM's interp_states and by hand."""

import math

import numpy as np
import pytest
import torch

from explorevla_rl.angles import principal_value
from explorevla_rl.scoring.trajectory import (
    knot_times_us,
    query_times_us,
    relative_to_global,
    resample_grouped,
    resample_to_states,
    unwrap_angles,
)

from ._cases import group_by_sampling, load_cases

F64 = torch.float64


def _angle_diff(a, b):
    return torch.remainder(a - b + math.pi, 2 * math.pi) - math.pi


def test_every_proposal_matches_navsim_interp_states():
    cases = load_cases()
    groups = group_by_sampling(cases.proposal_sampling, cases.proposal_poses)
    assert {key for key in groups} == {(8, 0.5), (40, 0.1)}
    total = 0
    for (_, interval_s), (case_idx, slot_idx, poses) in groups.items():
        states = resample_to_states(poses, cases.ego_pose[case_idx], interval_s=interval_s)
        expected = cases.interp_states[case_idx, slot_idx]
        assert states.shape == expected.shape
        assert (states[..., :2] - expected[..., :2]).abs().max() <= 1e-6
        assert _angle_diff(states[..., 2], expected[..., 2]).abs().max() <= 1e-6
        total += len(case_idx)
    assert total == 1600


def test_relative_to_global_by_hand():
    origin = torch.tensor([100.0, -50.0, math.pi / 2], dtype=F64)
    poses = torch.tensor([[2.0, 1.0, 0.25], [0.0, 0.0, math.pi]], dtype=F64)
    out = relative_to_global(poses, origin)
    expected = torch.tensor([[99.0, -48.0, math.pi / 2 + 0.25], [100.0, -50.0, -math.pi / 2]], dtype=F64)
    torch.testing.assert_close(out, expected, atol=1e-12, rtol=0)


def test_knot_times_reproduce_the_float_microsecond_quirk():
    # (j * 0.1 + 0.1) + t0 s does not always land on a whole 100 ms in binary floating point
    knots = knot_times_us(40, 0.1, 10_000_000)
    assert knots == tuple(10_000_000 + 100_000 * j for j in range(41))
    knots = knot_times_us(40, 0.1, 2_000_000)
    assert [j for j in range(41) if knots[j] != 2_000_000 + 100_000 * j] == [21]
    assert knots[21] == 4_099_999
    # a query time 1 us before the first knot is clipped onto it
    assert query_times_us(41, 0.1, 17_000_001)[0] == 17_000_000
    poses = torch.tensor([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], dtype=F64)
    states = resample_to_states(poses, torch.zeros(3, dtype=F64), interval_s=0.5, origin_time_us=17_000_001)
    assert states[0].tolist() == [0.0, 0.0, 0.0]
    assert knot_times_us(8, 0.5, 10_000_000) == tuple(10_000_000 + 500_000 * j for j in range(9))
    assert query_times_us(41, 0.1, 9_500_000)[:3] == (9_500_000, 9_600_000, 9_700_000)


def test_bad_sampling_raises_with_the_values():
    with pytest.raises(ValueError, match="num_poses >= 1 and interval_s > 0"):
        knot_times_us(8, 0.0, 10_000_000)
    with pytest.raises(ValueError, match=r"poses_rel \[\.\.\., P, 3\]"):
        resample_to_states(torch.zeros(8, 2, dtype=F64), torch.zeros(3, dtype=F64), interval_s=0.5)


def test_short_trajectory_holds_its_last_pose():
    poses = torch.tensor([[1.0 * k, 0.1 * k, 0.01 * k] for k in range(1, 5)], dtype=F64)  # 2 s at 0.5 s
    origin = torch.tensor([3.0, 4.0, 0.3], dtype=F64)
    states = resample_to_states(poses, origin, interval_s=0.5)
    last = relative_to_global(poses[-1:], origin)[0]
    assert states.shape == (41, 3)
    torch.testing.assert_close(states[20:], last.expand(21, 3), atol=1e-12, rtol=0)
    torch.testing.assert_close(states[0], origin)
    # on a knot it is the knot; 0.2 s is 40 % of the way from the current pose to the first knot
    knots = relative_to_global(poses, origin)
    torch.testing.assert_close(states[5], knots[0], atol=1e-12, rtol=0)
    torch.testing.assert_close(states[2], origin + 0.4 * (knots[0] - origin), atol=1e-12, rtol=0)


def test_heading_wraps_past_pi_through_the_short_way():
    origin = torch.tensor([0.0, 0.0, 3.0], dtype=F64)
    # relative headings 0.2 and 0.4: global 3.2 and 3.4 wrap to -3.083 and -2.883
    poses = torch.tensor([[5.0, 0.0, 0.2], [10.0, 0.0, 0.4]], dtype=F64)
    states = resample_to_states(poses, origin, interval_s=0.5)
    heading = states[:, 2]
    assert heading.min() >= -math.pi and heading.max() < math.pi
    unwrapped = 3.0 + torch.cat(
        [torch.linspace(0, 0.2, 6, dtype=F64), torch.linspace(0.2, 0.4, 6, dtype=F64)[1:]]
    )
    torch.testing.assert_close(heading[:11], principal_value(unwrapped), atol=1e-12, rtol=0)
    assert (heading[11:] == heading[10]).all()


def test_unwrap_matches_numpy_including_exact_pi_jumps():
    rng = np.random.default_rng(0)
    a = rng.uniform(-math.pi, math.pi, size=(64, 9)) * 2.0
    a[0, :3] = [0.0, math.pi, 0.0]  # exact +pi and -pi jumps: the boundary rule
    a[1, :3] = [math.pi, 0.0, math.pi]
    ours = unwrap_angles(torch.tensor(a), dim=-1).numpy()
    np.testing.assert_allclose(ours, np.unwrap(a, axis=-1), atol=1e-12, rtol=0)


def test_non_finite_pose_propagates_nan_without_touching_other_rows():
    poses = torch.zeros(2, 8, 3, dtype=F64)
    poses[..., 0] = torch.arange(1, 9, dtype=F64) * 4.0
    poses[1, 3, 1] = float("nan")
    states = resample_to_states(poses, torch.zeros(2, 3, dtype=F64), interval_s=0.5)
    assert torch.isfinite(states[0]).all()
    # the NaN knot is at 2.0 s: only queries in (1.5 s, 2.5 s) interpolate from it
    assert torch.isfinite(states[1, :16]).all() and torch.isfinite(states[1, 26:]).all()
    assert torch.isnan(states[1, 16:26, :2]).all() and torch.isfinite(states[1, :, 2]).all()


def test_output_follows_the_input_device_and_broadcasts_the_origin():
    poses = torch.rand(3, 2, 8, 3, dtype=F64, device="meta")
    origin = torch.rand(3, 1, 3, dtype=F64, device="meta")
    out = resample_to_states(poses, origin, interval_s=0.5)
    assert out.device.type == "meta" and out.shape == (3, 2, 41, 3)


def test_grouped_resampling_equals_one_call_per_row():
    g = torch.Generator().manual_seed(5)
    poses = torch.cumsum(torch.rand(5, 8, 3, generator=g, dtype=F64), dim=1)  # [5, 8, 3]
    origin = torch.rand(5, 3, generator=g, dtype=F64) * 100.0
    times = torch.tensor([10_000_000, 10_000_000, 12_300_000, 10_000_000, 12_300_000])
    interval = torch.tensor([0.5, 0.25, 0.5, 0.5, 0.5], dtype=F64)
    count = torch.tensor([8, 8, 4, 0, 8])
    out = resample_grouped(poses, origin, interval, times, count)
    for i in range(5):
        if count[i] == 0:  # no poses: the row stays at its origin
            assert torch.equal(out[i], origin[i].expand(41, 3))
            continue
        one = resample_to_states(
            poses[i : i + 1, : int(count[i])],
            origin[i : i + 1],
            interval_s=float(interval[i]),
            origin_time_us=int(times[i]),
        )
        assert torch.equal(out[i], one[0]), i
    same = resample_grouped(poses, origin, 0.5, torch.full((5,), 10_000_000))  # one group: one call
    assert torch.equal(same, resample_to_states(poses, origin, interval_s=0.5, origin_time_us=10_000_000))


@pytest.mark.parametrize("offset_m", [(1e5, 1e5), (6.5e5, 4.9e6), (5e6, -5e6)])
def test_float32_poses_at_utm_scale_give_the_float64_global_poses(offset_m):
    """A policy's float32 poses never pull the global origin down to float32 (0.5 m steps at 4.9e6 m)."""
    g = torch.Generator().manual_seed(1)
    scale = torch.tensor([12.0, 1.0, 0.2])
    poses32 = torch.cumsum(torch.rand(6, 8, 3, generator=g), dim=1) * scale  # [6, 8, 3] float32
    origin = torch.rand(6, 3, generator=g, dtype=F64) * 100.0
    origin[:, 0] += offset_m[0]
    origin[:, 1] += offset_m[1]
    origin[:, 2] = math.pi - 1e-3 * origin[:, 2] / 100.0  # headings near +pi
    want = resample_to_states(poses32.double(), origin, interval_s=0.5, origin_time_us=9_500_000)
    got = resample_to_states(poses32, origin, interval_s=0.5, origin_time_us=9_500_000)
    assert got.dtype == F64
    assert (got - want).abs().max().item() == 0.0
    grouped = resample_grouped(poses32, origin, 0.5, torch.full((6,), 9_500_000), torch.full((6,), 8))
    assert grouped.dtype == F64 and (grouped - want).abs().max().item() == 0.0
    assert relative_to_global(poses32, origin).dtype == F64

"""Comfort (v1), history comfort (v2 HC), extended comfort (v2 EC) and the Savitzky-Golay matrices."""

import math

import numpy as np
import pytest
import torch
from scipy.signal import savgol_filter

from explorevla_rl.scoring.comfort import (
    comfort_v1,
    comfort_v2_flags,
    extended_comfort,
    history_comfort,
    history_states,
    phase_unwrap,
    round8,
)
from explorevla_rl.scoring.savgol import savgol, savgol_matrix, time_step_s
from explorevla_rl.scoring.simulation import StateIndex

from ._cases import load_cases

F64 = torch.float64


def _history(cases):
    return history_states(cases.past_time_us, cases.past_pose, cases.past_velocity, cases.past_acceleration)


# ---------------------------------------------------------------- parity cases


def test_v1_comfort_flags_match_navsim_on_all_proposals():
    cases = load_cases()
    flags = comfort_v1(cases.sim_states)  # [200, 8, 6]
    assert flags.shape == (200, 8, 6) and flags.dtype == torch.bool
    assert (flags == cases.comfort_flags_v1).all()
    assert (flags.all(dim=-1).double() == cases.comfort_v1).all()
    # the file exercises failures of five of the six checks
    assert ((~flags).sum(dim=(0, 1)) > 0).sum() >= 5


def test_history_comfort_matches_navsim_on_all_proposals():
    cases = load_cases()
    hist, valid = _history(cases)
    assert hist.shape == (200, 14, 11) and valid.all()
    hc = history_comfort(hist[:, None], valid[:, None], cases.sim_states)
    assert hc.shape == (200, 8)
    assert (hc.double() == cases.hc).all()
    assert 0 < int((~hc).sum()) < hc.numel()


def test_extended_comfort_matches_navsim_on_all_proposals():
    cases = load_cases()
    ec = extended_comfort(cases.sim_states, cases.prev_sim_states)
    assert ec.shape == (200, 8)
    assert (ec.double() == cases.ec).all()
    assert 0 < int((~ec).sum()) < ec.numel()


# ---------------------------------------------------------------- Savitzky-Golay


@pytest.mark.parametrize(
    ("n", "window", "polyorder", "deriv"), [(41, 8, 2, 0), (55, 15, 2, 1), (36, 5, 3, 2)]
)
def test_savgol_matrix_equals_scipy_on_random_signals(n, window, polyorder, deriv):
    x = np.random.default_rng(n).normal(size=(4, n))
    expected = savgol_filter(x, window, polyorder, deriv=deriv, delta=0.1, axis=-1, mode="interp")
    ours = savgol(torch.tensor(x), window, polyorder, deriv=deriv, delta=0.1).numpy()
    np.testing.assert_allclose(ours, expected, atol=1e-10, rtol=1e-10)


def test_even_window_8_leads_by_half_a_sample_in_the_interior_only():
    ramp = torch.arange(41, dtype=F64)
    out = savgol(ramp, 8, 2)
    torch.testing.assert_close(out[:4], ramp[:4], atol=1e-12, rtol=0)  # polynomial fit at the edges
    torch.testing.assert_close(out[-4:], ramp[-4:], atol=1e-12, rtol=0)
    torch.testing.assert_close(out[4:-4], ramp[4:-4] + 0.5, atol=1e-12, rtol=0)


def test_window_is_clipped_to_the_length_and_matrices_are_cached():
    assert savgol_matrix(5, 8, 2) is savgol_matrix(5, 8, 2)
    torch.testing.assert_close(savgol_matrix(5, 8, 2), savgol_matrix(5, 5, 2))
    with pytest.raises(ValueError, match="polyorder < window"):
        savgol_matrix(3, 8, 3)
    assert time_step_s(55) == pytest.approx(0.1, abs=1e-15)


def test_round8_is_half_to_even_like_numpy():
    x = torch.tensor([0.125e-6, 0.375e-6, -0.125e-6, 1.234567891, 2.5e-8, 1.5e-8], dtype=F64)
    np.testing.assert_array_equal(round8(x).numpy(), np.round(x.numpy(), 8))


def test_phase_unwrap_removes_two_pi_jumps():
    h = torch.tensor([3.0, 3.1, -3.1, -3.0, 3.1], dtype=F64)
    out = phase_unwrap(h)
    expected = torch.tensor([3.0, 3.1, 2 * math.pi - 3.1, 2 * math.pi - 3.0, 3.1], dtype=F64)
    torch.testing.assert_close(out, expected)


# ---------------------------------------------------------------- properties


def _steady(n=41, speed=10.0):
    states = torch.zeros(n, 11, dtype=F64)
    states[:, StateIndex.X] = torch.arange(n, dtype=F64) * speed * 0.1
    states[:, StateIndex.VELOCITY_X] = speed
    return states


def test_each_v1_flag_trips_on_its_own_signal():
    base = _steady()
    batch = base.expand(6, 41, 11).clone()
    batch[0, :, StateIndex.ACCELERATION_X] = 3.0  # above 2.40
    batch[1, :, StateIndex.ACCELERATION_Y] = 5.0  # above 4.89
    t = torch.arange(41, dtype=F64) * 0.1
    # v1 fits one quadratic over all 41 states for jerk, so only a steady ramp trips it (with the
    # acceleration bound, as in the parity cases)
    batch[2, :, StateIndex.ACCELERATION_Y] = 9.0 * t  # |a| ramps at 9 m/s^3
    batch[3, :, StateIndex.ACCELERATION_X] = 2.0 - 4.5 * t  # lon jerk -4.5 m/s^3
    batch[4, :, StateIndex.HEADING] = 1.0 * t**2  # yaw accel 2.0 rad/s^2 (yaw rate < 0.95 until 0.47 s)
    batch[5, :, StateIndex.HEADING] = 1.2 * t  # yaw rate 1.2 rad/s
    flags = comfort_v1(batch)
    assert not flags[0, 0] and not flags[1, 1] and not flags[2, 2] and not flags[3, 3]
    assert not flags[4, 4] and not flags[5, 5]
    assert comfort_v1(base).all()


def test_yaw_checks_ignore_the_wrap_past_pi():
    t = torch.arange(41, dtype=F64) * 0.1
    states = _steady()
    states[:, StateIndex.HEADING] = torch.remainder(3.0 + 0.5 * t + math.pi, 2 * math.pi) - math.pi
    assert comfort_v1(states).all()  # 0.5 rad/s steady turn through +-pi


def test_v2_longitudinal_acceleration_is_centre_shifted():
    states = _steady(55)
    states[:, StateIndex.ACCELERATION_X] = 2.0
    states[:, StateIndex.ANGULAR_VELOCITY] = 0.0
    assert comfort_v2_flags(states)[0]
    states[:, StateIndex.ANGULAR_VELOCITY] = 0.6  # 2.0 + 1.461 * 0.36 = 2.53 > 2.40
    assert not comfort_v2_flags(states)[0]


def test_history_states_sample_14_or_15_and_pad_with_a_mask():
    t_us = torch.tensor(
        [[8_500_000, 9_000_000, 9_500_000, 10_000_000], [8_499_999, 9_000_000, 9_500_000, 10_000_000]]
    )
    pose = torch.zeros(2, 4, 3, dtype=F64)
    pose[..., 0] = torch.tensor([0.0, 5.0, 10.0, 15.0], dtype=F64)
    pose[..., 2] = torch.tensor([3.0, 3.1, -3.1, -3.0], dtype=F64)  # wraps past pi
    vel = torch.zeros(2, 4, 2, dtype=F64)
    vel[..., 0] = 10.0
    acc = torch.zeros(2, 4, 2, dtype=F64)
    acc[..., 0] = torch.tensor([0.0, 1.0, 2.0, 3.0], dtype=F64)
    states, valid = history_states(t_us, pose, vel, acc)
    assert states.shape == (2, 15, 11)
    assert valid.sum(dim=-1).tolist() == [14, 15]
    assert (states[0, 14] == 0).all()
    torch.testing.assert_close(states[0, :14, StateIndex.X], torch.arange(14, dtype=F64), atol=1e-9, rtol=0)
    torch.testing.assert_close(
        states[0, :14, StateIndex.ACCELERATION_X], torch.arange(14, dtype=F64) * 0.2, atol=1e-9, rtol=0
    )
    heading = states[0, :14, StateIndex.HEADING]
    assert heading.min() >= -math.pi and heading.max() < math.pi
    knots = np.unwrap([3.0, 3.1, -3.1, -3.0])
    unwrapped = torch.tensor(np.interp(np.arange(14) * 0.1, [0.0, 0.5, 1.0, 1.5], knots), dtype=F64)
    torch.testing.assert_close(heading, torch.remainder(unwrapped + math.pi, 2 * math.pi) - math.pi)
    assert (states[..., [7, 8, 9, 10]] == 0).all()
    with pytest.raises(ValueError, match="ego_pose must be"):
        history_states(t_us, pose[:, :3], vel, acc)


def test_history_lengths_use_their_own_filters():
    t14 = torch.tensor([8_500_000, 9_000_000, 9_500_000, 10_000_000])
    t15 = torch.tensor([8_499_999, 9_000_000, 9_500_000, 10_000_000])
    pose = torch.zeros(4, 3, dtype=F64)
    pose[:, 0] = torch.tensor([0.0, 5.0, 10.0, 15.0], dtype=F64)
    vel = torch.tensor([[10.0, 0.0]] * 4, dtype=F64)
    acc = torch.zeros(4, 2, dtype=F64)
    sim = torch.zeros(3, 41, 11, dtype=F64)
    sim[1, 10:, StateIndex.ACCELERATION_X] = -4.2
    sim[2, :, StateIndex.HEADING] = torch.arange(41, dtype=F64) * 0.1  # 1 rad/s
    mixed_hist, mixed_valid = history_states(torch.stack([t14, t15]), pose.expand(2, 4, 3), vel, acc)
    batch = history_comfort(mixed_hist[:, None], mixed_valid[:, None], sim)  # [2, 3]
    for row, t_us in enumerate((t14, t15)):
        hist, valid = history_states(t_us, pose, vel, acc)
        alone = history_comfort(hist, valid, sim)
        assert batch[row].tolist() == alone.tolist() == [True, False, False]
        seq = torch.cat([hist[valid].expand(3, -1, -1), sim], dim=1)
        assert (comfort_v2_flags(seq).all(dim=-1) == alone).all()


def test_extended_comfort_compares_the_overlap_at_equal_absolute_times():
    cases = load_cases()
    a, b = cases.sim_states[:20], cases.prev_sim_states[:20]
    # a previous plan that drove exactly the current one, 0.5 s earlier, is comfortable whatever it did
    # before; the same plan without the shift is not always
    shifted = torch.cat([b[..., :5, :], a[..., :36, :]], dim=-2)
    assert extended_comfort(a, shifted).all()
    assert not extended_comfort(a, a).all()
    with pytest.raises(ValueError, match="0 < overlap < T"):
        extended_comfort(a, b, overlap=0)
    with pytest.raises(ValueError, match=r"\[\.\.\., T, 11\]"):
        extended_comfort(a[..., :5], b)


def test_non_finite_states_fail_comfort_instead_of_raising():
    states = _steady().expand(2, 41, 11).clone()
    states[1, 7, StateIndex.ACCELERATION_X] = float("nan")
    flags = comfort_v1(states)
    assert flags[0].all() and not flags[1, 0]

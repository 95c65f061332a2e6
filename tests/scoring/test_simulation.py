"""LQR tracker + kinematic bicycle: NAVSIM's simulated states for all 200 cases, and hand-made properties."""

import math

import numpy as np
import pytest
import torch

from explorevla_rl.scoring.simulation import (
    NUM_STEPS,
    StateIndex,
    _velocity_normal,
    fit_curvature_profile,
    fit_velocity_profile,
    initial_state,
    simulate,
)
from explorevla_rl.scoring.trajectory import resample_to_states

from ._cases import group_by_sampling, load_cases

F64 = torch.float64
TOL = 1e-6


def _max_state_diff(ours, theirs):
    diff = (ours - theirs).abs()
    heading = torch.remainder(ours[..., 2] - theirs[..., 2] + math.pi, 2 * math.pi) - math.pi
    diff[..., 2] = heading.abs()
    return diff.max().item()


def _ego_initial(cases):
    return initial_state(cases.ego_pose, cases.ego_velocity, cases.ego_acceleration, cases.ego_steering)


def test_all_1600_proposals_in_one_call_match_navsim():
    cases = load_cases()
    refs, expected, case_rows = [], [], []
    for (_, interval_s), (case_idx, slot_idx, poses) in group_by_sampling(
        cases.proposal_sampling, cases.proposal_poses
    ).items():
        refs.append(resample_to_states(poses, cases.ego_pose[case_idx], interval_s=interval_s))
        expected.append(cases.sim_states[case_idx, slot_idx])
        case_rows.append(case_idx)
    reference = torch.cat(refs)  # [1600, 41, 3]
    states = simulate(reference, _ego_initial(cases)[torch.cat(case_rows)])
    assert states.shape == (1600, 41, 11) and states.dtype == F64
    assert _max_state_diff(states, torch.cat(expected)) <= TOL


def test_reference_and_human_trajectories_match_navsim():
    cases = load_cases()
    s0 = _ego_initial(cases)
    assert {s for s in cases.reference_sampling} == {(50, 0.1)}
    pdm_ref = resample_to_states(torch.stack(cases.reference_poses), cases.ego_pose, interval_s=0.1)
    assert _max_state_diff(simulate(pdm_ref, s0), cases.reference_sim_states) <= TOL
    human = resample_to_states(torch.stack(cases.human_poses), cases.ego_pose, interval_s=0.5)
    assert _max_state_diff(simulate(human, s0), cases.human_sim_states) <= TOL


def test_previous_frame_simulated_from_prev_ego_matches_navsim():
    cases = load_cases()
    prev0 = initial_state(cases.prev_pose, cases.prev_velocity, cases.prev_acceleration, cases.prev_steering)
    poses = torch.stack([torch.stack(row) for row in cases.prev_poses])  # [200, 8, 8, 3]
    t0_us = set(cases.prev_time_us)
    assert t0_us == {9_500_000}
    ref = resample_to_states(poses, cases.prev_pose[:, None], interval_s=0.5, origin_time_us=t0_us.pop())
    assert _max_state_diff(simulate(ref, prev0[:, None]), cases.prev_sim_states) <= TOL


def test_initial_state_layout_and_row_zero():
    def t(x):
        return torch.tensor(x, dtype=F64)

    s0 = initial_state(t([1.0, 2.0, 3.0]), t([4.0, 0.5]), t([0.25, -0.5]), t(0.1))
    assert s0.dtype == F64
    assert s0.tolist() == [1.0, 2.0, 3.0, 4.0, 0.5, 0.25, -0.5, 0.1, 0.0, 0.0, 0.0]
    ref = torch.zeros(41, 3, dtype=F64)
    assert simulate(ref, s0)[0].tolist() == s0.tolist()
    with pytest.raises(ValueError, match="velocity_mps must have a last axis of size 2"):
        initial_state(torch.zeros(3), torch.zeros(3), torch.zeros(2), torch.tensor(0.0))


def test_leading_dims_rows_and_the_initial_row():
    g = torch.Generator().manual_seed(3)
    t = torch.arange(41, dtype=F64) * 0.1
    speed = 2.0 + 10.0 * torch.rand(6, 1, generator=g, dtype=F64)
    curve = 0.05 * torch.randn(6, 1, generator=g, dtype=F64)
    ref = torch.stack([speed * t, speed * t * curve * t, curve * speed * t], dim=-1)  # [6, 41, 3]
    s0 = torch.zeros(6, 11, dtype=F64)
    s0[:, StateIndex.VELOCITY_X] = torch.tensor([0.0, 0.1, 3.0, 5.0, 8.0, 12.0], dtype=F64)  # incl. stopping
    s0[:, StateIndex.VELOCITY_Y] = 0.3  # kept at step 0 only
    s0[:, StateIndex.STEERING_ANGLE] = 0.02
    states = simulate(ref.reshape(2, 3, 41, 3), s0.reshape(2, 3, 11))
    assert states.shape == (2, 3, 41, 11) and states.is_contiguous()
    flat = states.reshape(6, 41, 11)
    assert torch.equal(flat[:, 0], s0)
    assert (flat[:, 1:, StateIndex.VELOCITY_Y] == 0).all() and (
        flat[:, 1:, StateIndex.ACCELERATION_Y] == 0
    ).all()
    for i in range(6):  # each row alone gives the same states (to the BLAS product's round-off)
        assert torch.allclose(simulate(ref[i], s0[i]), flat[i], rtol=0.0, atol=1e-12)


def _straight(speed_mps, heading_rad=0.0, origin=(0.0, 0.0)):
    t = torch.arange(41, dtype=F64) * 0.1
    x = origin[0] + speed_mps * t * math.cos(heading_rad)
    y = origin[1] + speed_mps * t * math.sin(heading_rad)
    ref = torch.stack([x, y, torch.full_like(t, heading_rad)], dim=-1)
    s0 = initial_state(
        torch.tensor([origin[0], origin[1], heading_rad], dtype=F64),
        torch.tensor([speed_mps, 0.0], dtype=F64),
        torch.zeros(2),
        torch.tensor(0.0),
    )
    return ref, s0


def test_straight_constant_speed_is_tracked_exactly():
    ref, s0 = _straight(8.0, heading_rad=0.7, origin=(4.5e5, 5.2e6))  # UTM-scale coordinates
    states = simulate(ref, s0)
    lateral = -(states[:, 0] - ref[:, 0]) * math.sin(0.7) + (states[:, 1] - ref[:, 1]) * math.cos(0.7)
    assert lateral.abs().max() < 1e-6
    assert (states[:, StateIndex.VELOCITY_X] - 8.0).abs().max() < 1e-7
    assert states[:, StateIndex.STEERING_ANGLE].abs().max() < 1e-7  # round-off of 5e6 m coordinates
    assert (states[:, StateIndex.HEADING] - 0.7).abs().max() < 1e-8


def test_velocity_fit_of_constant_speed_is_that_speed():
    ref, _ = _straight(6.0, heading_rad=-2.0)
    v = fit_velocity_profile(ref)
    assert v.shape == (40,)
    torch.testing.assert_close(v, torch.full((40,), 6.0, dtype=F64), atol=1e-9, rtol=0)


def _navsim_velocity_normal(headings):
    """The velocity fit's normal matrix built literally as NAVSIM does (design matrix + banded quirk)."""
    m = len(headings)
    dt = 0.1
    col = np.zeros(2 * m)
    col[0::2], col[1::2] = np.cos(headings), np.sin(headings)
    a = np.repeat(col[:, None] * dt**2, m, axis=1)
    a[:, 0] = col * dt
    a[np.repeat(np.triu(np.ones((m, m), dtype=bool), k=1), 2, axis=0)] = 0.0
    banded = np.zeros((m - 2, m - 1))
    eye = np.eye(m - 2)
    banded[:, 1:] = eye
    banded[:, :-1] = -eye  # overwrites most of the +1 band: the quirk
    reg = np.block([np.zeros((m - 2, 1)), banded])
    return a.T @ a + 1e-4 * reg.T @ reg


def test_velocity_normal_matrix_equals_navsim_design_with_the_banded_quirk():
    headings = np.random.default_rng(1).uniform(-math.pi, math.pi, 40)
    navsim = _navsim_velocity_normal(headings)
    np.testing.assert_allclose(_velocity_normal(40).numpy(), navsim, rtol=0, atol=1e-15)


def test_velocity_fit_matches_the_literal_least_squares():
    rng = np.random.default_rng(3)
    poses = np.cumsum(rng.normal(size=(41, 3)) * [0.8, 0.8, 0.1], axis=0)
    dt = 0.1
    d = np.diff(poses[:, :2], axis=0)
    headings = poses[:-1, 2]
    m = 40
    col = np.zeros(2 * m)
    col[0::2], col[1::2] = np.cos(headings), np.sin(headings)
    a = np.repeat(col[:, None] * dt**2, m, axis=1)
    a[:, 0] = col * dt
    a[np.repeat(np.triu(np.ones((m, m), dtype=bool), k=1), 2, axis=0)] = 0.0
    z = np.linalg.pinv(_navsim_velocity_normal(headings)) @ a.T @ d.reshape(-1)
    expected = z[0] + np.concatenate([[0.0], np.cumsum(z[1:] * dt)])
    ours = fit_velocity_profile(torch.tensor(poses)).numpy()
    np.testing.assert_allclose(ours, expected, atol=1e-9, rtol=1e-9)


def test_curvature_fit_matches_the_literal_least_squares():
    rng = np.random.default_rng(2)
    poses = np.cumsum(rng.normal(size=(41, 3)) * [1.0, 1.0, 0.05], axis=0)
    v = rng.uniform(0.0, 12.0, 40)
    dt = 0.1
    dtheta = np.arctan2(np.sin(np.diff(poses[:, 2])), np.cos(np.diff(poses[:, 2])))
    c = np.tri(40)
    c[:, 0] = v * dt
    c[1:, 1:] *= (v * dt**2)[1:, None]
    q = 1e-2 * np.eye(40)
    q[0, 0] = 1e-10
    w = np.linalg.pinv(c.T @ c + q) @ c.T @ dtheta
    expected = w[0] + np.concatenate([[0.0], np.cumsum(w[1:] * dt)])
    ours = fit_curvature_profile(torch.tensor(poses), torch.tensor(v)).numpy()
    np.testing.assert_allclose(ours, expected, atol=1e-9, rtol=1e-9)


def test_stopped_reference_and_ego_stay_stopped():
    ref = torch.tensor([10.0, -3.0, 1.0], dtype=F64).expand(41, 3)
    s0 = initial_state(torch.tensor([10.0, -3.0, 1.0]), torch.zeros(2), torch.zeros(2), torch.tensor(0.0))
    states = simulate(ref, s0)
    assert (states[:, :3] == ref).all()
    assert (states[:, 3:] == 0).all()


def test_slow_ego_on_stop_reference_uses_the_p_controller():
    ref = torch.zeros(41, 3, dtype=F64)
    s0 = initial_state(torch.zeros(3), torch.tensor([0.1, 0.0], dtype=F64), torch.zeros(2), torch.tensor(0.0))
    states = simulate(ref, s0)
    # a_cmd = -0.5 (v - 0), lagged by dt / (dt + 0.2): one step by hand
    dt = 100_000 * 1e-6
    a1 = dt / (dt + 0.2) * (-0.5 * 0.1)
    assert states[1, StateIndex.ACCELERATION_X].item() == pytest.approx(a1, abs=1e-15)
    assert states[1, StateIndex.VELOCITY_X].item() == pytest.approx(0.1 + dt * a1, abs=1e-15)
    assert (states[:, StateIndex.STEERING_RATE] == 0).all()


def test_heading_stays_wrapped_when_turning_past_pi():
    t = torch.arange(41, dtype=F64) * 0.1
    radius, speed = 20.0, 8.0
    phi = 3.0 + speed * t / radius  # heading 3.0 -> 4.6 rad, crosses pi
    ref = torch.stack([radius * torch.sin(phi), -radius * torch.cos(phi), phi], dim=-1)
    ref[:, 2] = torch.remainder(ref[:, 2] + math.pi, 2 * math.pi) - math.pi
    s0 = initial_state(ref[0], torch.tensor([speed, 0.0]), torch.zeros(2), torch.tensor(0.0))
    states = simulate(ref, s0)
    heading = states[:, StateIndex.HEADING]
    assert heading.min() >= -math.pi and heading.max() < math.pi
    assert (heading > 2.5).any() and (heading < -2.5).any()
    err = torch.remainder(heading - ref[:, 2] + math.pi, 2 * math.pi) - math.pi
    # the tracker follows the circle through the wrap (it starts with zero steering, so it lags a little)
    assert err.abs().max() < 0.2 and err[-1].abs() < 0.02
    assert (torch.hypot(states[:, 0] - ref[:, 0], states[:, 1] - ref[:, 1])).max() < 2.0


def test_leading_dims_broadcast_and_equal_the_flat_batch():
    cases = load_cases()
    case_idx, _, poses = group_by_sampling(cases.proposal_sampling, cases.proposal_poses)[(8, 0.5)]
    case_idx, poses = case_idx[:12], poses[:12]
    ref = resample_to_states(poses, cases.ego_pose[case_idx], interval_s=0.5)
    s0 = _ego_initial(cases)[case_idx]
    flat = simulate(ref, s0)
    shaped = simulate(ref.reshape(3, 4, 41, 3), s0.reshape(3, 4, 11))
    torch.testing.assert_close(shaped.reshape(12, 41, 11), flat, atol=0, rtol=0)
    one_initial = simulate(ref[:4], s0[0])  # initial broadcast over the proposals
    torch.testing.assert_close(one_initial, simulate(ref[:4], s0[0].expand(4, 11)), atol=0, rtol=0)


def test_non_finite_reference_gives_nan_rows_only():
    ref, s0 = _straight(5.0)
    batch = ref.expand(3, 41, 3).clone()
    batch[1, 17, 0] = float("nan")
    states = simulate(batch, s0)
    assert torch.isfinite(states[[0, 2]]).all()
    assert torch.isnan(states[1, 1:]).any()
    # identical rows: equal up to the round-off of where a row falls in a vectorized kernel
    torch.testing.assert_close(states[0], states[2], atol=1e-12, rtol=0)


def test_shape_errors_name_the_expected_layout():
    with pytest.raises(ValueError, match=r"trajectory \[\.\.\., 41, 3\]"):
        simulate(torch.zeros(40, 3, dtype=F64), torch.zeros(11, dtype=F64))
    with pytest.raises(ValueError, match=r"initial \[\.\.\., 11\]"):
        simulate(torch.zeros(41, 3, dtype=F64), torch.zeros(7, dtype=F64))


def test_output_follows_the_input_device():
    ref = torch.zeros(2, NUM_STEPS + 1, 3, dtype=F64, device="meta")
    s0 = torch.zeros(2, 11, dtype=F64, device="meta")
    try:
        out = simulate(ref, s0)
    except NotImplementedError as err:  # a kernel without a meta implementation
        pytest.skip(f"meta tensors unsupported by this torch build: {err}")
    assert out.device.type == "meta" and out.shape == (2, 41, 11)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    ref, s0 = _straight(7.0, heading_rad=0.3)
    ref = ref.expand(5, 41, 3).clone()
    ref[:, 20:, 1] += torch.linspace(0, 2, 5, dtype=F64)[:, None]
    cpu = simulate(ref, s0)
    gpu = simulate(ref.cuda(), s0.cuda())
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(gpu.cpu(), cpu, atol=1e-9, rtol=0)


def test_utm_scale_coordinates_give_the_same_motion():
    cases = load_cases()
    shift = torch.tensor([6.5e5, 4.9e6, 0.0], dtype=F64)  # UTM-like magnitudes
    case_idx, slot_idx, poses = group_by_sampling(cases.proposal_sampling, cases.proposal_poses)[(8, 0.5)]
    results = []
    for offset in (torch.zeros(3, dtype=F64), shift):
        ego = cases.ego_pose[case_idx] + offset
        s0 = initial_state(
            ego, cases.ego_velocity[case_idx], cases.ego_acceleration[case_idx], cases.ego_steering[case_idx]
        )
        states = simulate(resample_to_states(poses, ego, interval_s=0.5), s0)
        states[..., :2] -= offset[:2]
        results.append(states)
    assert _max_state_diff(results[1], results[0]) < 1e-7
    assert _max_state_diff(results[1], cases.sim_states[case_idx, slot_idx]) <= TOL


def _literal_navsim_simulate():
    """The literal NumPy transcription of the official simulation kept in benchmarks/bench_simulation.py."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "bench_simulation.py"
    spec = importlib.util.spec_from_file_location("_bench_simulation", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.numpy_simulate


def test_matches_the_literal_official_algorithm_on_stress_inputs():
    # beyond the parity cases: UTM coordinates, reversing, large tracking errors, nonzero initial
    # steering and accelerations, steering saturation at pi / 3
    numpy_simulate = _literal_navsim_simulate()
    g = torch.Generator().manual_seed(5)
    n = 96
    t = torch.arange(1, 9, dtype=F64) * 0.5
    speed = torch.rand(n, 1, generator=g, dtype=F64) * 45 - 3
    poses = torch.stack(
        [
            speed * t + torch.randn(n, 8, generator=g, dtype=F64),
            2 * torch.randn(n, 8, generator=g, dtype=F64).cumsum(-1),
            0.6 * torch.randn(n, 8, generator=g, dtype=F64).cumsum(-1),
        ],
        dim=-1,
    )
    origin = torch.cat(
        [
            5e5 + 1e4 * torch.rand(n, 1, generator=g, dtype=F64),
            4e6 + 1e4 * torch.rand(n, 1, generator=g, dtype=F64),
            (torch.rand(n, 1, generator=g, dtype=F64) - 0.5) * 2 * math.pi,
        ],
        dim=-1,
    )
    ref = resample_to_states(poses, origin, interval_s=0.5)
    start = origin + torch.cat(
        [2 * torch.randn(n, 2, generator=g, dtype=F64), 0.3 * torch.randn(n, 1, generator=g, dtype=F64)], -1
    )
    velocity = torch.cat(
        [speed.abs() * torch.rand(n, 1, generator=g, dtype=F64), torch.zeros(n, 1, dtype=F64)], -1
    )
    s0 = initial_state(
        start,
        velocity,
        torch.randn(n, 2, generator=g, dtype=F64),
        (torch.rand(n, generator=g, dtype=F64) - 0.5) * 1.5,
    )
    ours = simulate(ref, s0)
    theirs = torch.from_numpy(numpy_simulate(ref.numpy(), s0.numpy()))
    assert (ours[..., StateIndex.STEERING_ANGLE].abs() >= math.pi / 3 - 1e-12).any(dim=-1).sum() > 10
    assert _max_state_diff(ours, theirs) < 1e-8


def test_initial_state_from_python_numbers_keeps_float64_values():
    """Numbers and lists go to float64 directly, not through float32 (a 6.5e5 m x would lose 3 cm)."""
    x_m, y_m, v_mps = 6.5e5 + 0.123456, 4.9e6 + 0.654321, 7.38259967
    s = initial_state([x_m, y_m, 3.1], [v_mps, 0.0], [0.89021332, 0.0], 0.01)
    assert s.dtype == F64
    assert s[: StateIndex.VELOCITY_X + 1].tolist() == [x_m, y_m, 3.1, v_mps]
    assert s[StateIndex.ACCELERATION_X].item() == 0.89021332 and s[StateIndex.STEERING_ANGLE].item() == 0.01


@pytest.mark.parametrize("offset_m", [(1e5, 1e5), (6.5e5, 4.9e6), (5e6, 5e6)])
def test_previous_frames_at_utm_scale_near_pi_with_long_displacements_are_exact(offset_m):
    """The previous frame's proposals (relative to the ego 0.5 s earlier) at UTM scale, headings near +-pi
    and up to 160 m long, simulate as the same frames at the origin shifted back (translation changes
    nothing in exact arithmetic: a float32 step or a lost low digit would show here)."""
    g = torch.Generator().manual_seed(3)
    n = 256
    speed = 40.0 * torch.rand(n, 1, generator=g, dtype=F64)
    accel = 6.0 * (torch.rand(n, 1, generator=g, dtype=F64) - 0.5)
    curvature = 0.1 * (torch.rand(n, 1, generator=g, dtype=F64) - 0.5)
    t = torch.arange(1, 9, dtype=F64) * 0.5
    s = speed * t + 0.5 * accel * t**2
    yaw = curvature * s
    poses = torch.stack([torch.sin(yaw) / curvature, (1 - torch.cos(yaw)) / curvature, yaw], -1)  # [n, 8, 3]
    heading = math.pi - 2e-3 * torch.rand(n, generator=g, dtype=F64)
    heading = torch.where(torch.rand(n, generator=g) < 0.5, heading, -heading)  # both sides of +-pi
    xy = 100.0 * torch.rand(n, 2, generator=g, dtype=F64)
    local = torch.cat([xy, heading[:, None]], -1)  # [n, 3] previous ego poses near the origin
    shift = torch.tensor([*offset_m, 0.0], dtype=F64)
    states = []
    for origin in (local, local + shift):
        s0 = initial_state(origin, torch.cat([speed, 0 * speed], -1), torch.cat([accel, 0 * accel], -1), 0.0)
        ref = resample_to_states(poses, origin, interval_s=0.5, origin_time_us=9_500_000)
        states.append(simulate(ref, s0))
    states[1][..., :2] -= shift[:2]
    assert s.amax() > 150.0  # long previous-frame displacements
    assert _max_state_diff(states[1], states[0]) < 1e-7

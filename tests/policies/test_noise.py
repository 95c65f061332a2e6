"""Trajectory noise models and their distribution: round trips, hand-computed offsets, exact log-probs, KL."""

import math

import pytest
import torch

from explorevla_rl import choices
from explorevla_rl.angles import wrap_angle
from explorevla_rl.policies import functional as PF
from explorevla_rl.policies.distribution import TrajectoryDistribution
from explorevla_rl.policies.noise import (
    NOISE_MODELS,
    KinematicNoise,
    PerPoseNoise,
    TimeBasisNoise,
    make_noise,
)

_DTYPE = torch.float64  # exactness checks


def _curving_plans(n=5, seed=0):
    """Plans that drive forward at 4-12 m/s and curve gently left or right, headings along the path."""
    g = torch.Generator().manual_seed(seed)
    speed = 4 + 8 * torch.rand(n, 1, generator=g, dtype=_DTYPE)  # [n, 1] m/s
    yaw_rate = 0.2 * (torch.rand(n, 1, generator=g, dtype=_DTYPE) - 0.5)  # [n, 1] rad/s
    t = 0.5 * torch.arange(1, 9, dtype=_DTYPE)  # [8]
    heading = yaw_rate * t  # [n, 8]
    dt = 0.5
    step_heading = yaw_rate * (t - 0.25)  # the segment's direction at its middle
    x = (speed * dt * torch.cos(step_heading)).cumsum(-1)
    y = (speed * dt * torch.sin(step_heading)).cumsum(-1)
    return torch.stack([x, y, heading], dim=-1)  # [n, 8, 3]


MODELS = [PerPoseNoise(), TimeBasisNoise(), TimeBasisNoise(heading="held"), KinematicNoise(),
          KinematicNoise(degree=3, speed_std_mps=(1.0, 0.5, 0.2), direction_std_rad=(0.02, 0.02, 0.01)),
          KinematicNoise(explore_direction=False), KinematicNoise(smoothing_std=0.5),
          KinematicNoise(explore_direction=False, smoothing_std=1.0, smoothing_degree=3)]


def _jittery(loc):
    """``loc`` with its last pose 4 m short, as a stage-1 plan whose last pose falls short."""
    out = loc.clone()
    out[..., -1, 0] -= 4.0
    return out


def test_the_registry_matches_the_torch_free_names():
    import inspect

    assert tuple(NOISE_MODELS) == choices.NOISE_MODELS
    for name, model in NOISE_MODELS.items():
        params = [p for p in inspect.signature(model).parameters if p not in ("num_poses", "interval_s")]
        assert tuple(params) == choices.NOISE_SETTINGS[name], name


@pytest.mark.parametrize("noise", MODELS, ids=repr)
def test_coefficients_round_trip_and_samples_hold_nothing(noise):
    loc = _curving_plans()
    c = torch.randn(loc.shape[0], noise.num_coefficients, dtype=_DTYPE) * 0.5
    action = noise.perturb(loc, c)
    torch.testing.assert_close(noise.coefficients(action, loc), c, atol=1e-9, rtol=0)
    assert float(noise.hold_residual(action, loc).abs().max()) < 1e-9


def test_polynomial_fit_matrix_reproduces_polynomials_and_fits_by_hand():
    times = 0.5 * torch.arange(1, 9, dtype=_DTYPE)
    fit = PF.polynomial_fit_matrix(times, degree=2)
    quadratic = 3.0 * times - 0.25 * times**2  # through the origin: in the span
    torch.testing.assert_close(fit @ quadratic, quadratic, atol=1e-12, rtol=0)
    # degree 1 through the origin: slope sum(t x) / sum(t^2), by hand for x = 1 at the last pose only
    line = PF.polynomial_fit_matrix(times, degree=1) @ torch.eye(8, dtype=_DTYPE)[-1]
    torch.testing.assert_close(line, times * 4.0 / float((times**2).sum()), atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match=r"needs a degree in 1 \.\. 7, got 8"):
        PF.polynomial_fit_matrix(times, degree=8)


def test_a_unit_smoothing_step_gives_the_fit_and_a_smooth_plan_barely_moves():
    noise = KinematicNoise(smoothing_std=0.5)
    assert noise.num_coefficients == 5 and noise.std(torch.zeros(1, 8, 3), None)[0, -1] == 0.5
    smooth = _curving_plans(n=3)[..., :3]
    smooth[..., 0] = 5.0 * 0.5 * torch.arange(1, 9, dtype=_DTYPE)  # straight x at 5 m/s: in the span
    smooth[..., 1:] = 0.0
    step = torch.zeros(3, 5, dtype=_DTYPE)
    step[:, -1] = 1.0
    moved = noise.perturb(smooth, step) - smooth
    assert 0 < float(moved.norm(dim=(-1, -2)).max()) <= PF.MIN_SMOOTHING_M + 1e-12  # only the floor
    jittery = _jittery(smooth)
    fitted = noise.perturb(jittery, step)
    times = 0.5 * torch.arange(1, 9, dtype=_DTYPE)
    expected_x = PF.polynomial_fit_matrix(times, degree=2) @ jittery[0, :, 0]
    torch.testing.assert_close(fitted[0, :, 0], expected_x + moved[0, :, 0], atol=1e-12, rtol=0)
    speeds = torch.diff(expected_x, prepend=expected_x.new_zeros(1)) / 0.5  # [8] m/s per segment
    torch.testing.assert_close(torch.diff(speeds, n=2), torch.zeros(6, dtype=_DTYPE), atol=1e-9, rtol=0)
    assert float(jittery[0, -1, 0] - jittery[0, -2, 0]) < 0 < float(speeds[-1])  # no more backing up


def test_smoothing_removes_the_comfort_failure_of_a_short_last_pose():
    from explorevla_rl.scenes.synthetic.world import generate_scene
    from explorevla_rl.scoring.scorer import PDMScorer

    scene = generate_scene(seed=3, road_type="straight", image_hw=(8, 14))
    plan = _jittery(scene.expert_poses.double()[None])  # [1, 8, 3]
    noise = KinematicNoise(smoothing_std=0.5)
    step = torch.zeros(1, 5, dtype=_DTYPE)
    step[:, -1] = 1.0
    candidates = torch.stack([plan, noise.perturb(plan, step)], dim=1)  # [1, 2, 8, 3]
    comfort = PDMScorer("v1")(scene.unsqueeze(0), candidates)["comfort"]
    assert comfort.tolist() == [[0.0, 1.0]]


def test_time_basis_offsets_by_hand():
    noise = TimeBasisNoise(degree=2, heading="held")
    loc = torch.zeros(1, 8, 3, dtype=_DTYPE)
    action = noise.perturb(loc, torch.tensor([[2.0, 1.0, 0.0, -4.0]], dtype=_DTYPE))  # x 2s + s^2, y -4s^2
    s = torch.arange(1, 9, dtype=_DTYPE) / 8  # t / T
    torch.testing.assert_close(action[0, :, 0], 2 * s + s**2)
    torch.testing.assert_close(action[0, :, 1], -4 * s**2)
    assert action[0, :, 2].abs().max() == 0  # held heading


def test_time_basis_derived_heading_follows_the_path():
    plans = _curving_plans()
    bent = TimeBasisNoise(heading="derived").perturb(plans, torch.tensor([[0.0, 0.0, 0.0, 1.5]]).double()
                                                     .expand(plans.shape[0], 4))
    turned = bent[..., 2] - plans[..., 2]
    assert bool((turned[:, 1:] > 0).all())  # a path bent to the left turns every heading left
    assert bool((turned[:, 1:].diff(dim=-1) > 0).all())  # ever more as the bend grows


def test_kinematic_speed_and_direction_offsets_by_hand():
    noise = KinematicNoise(degree=1, speed_std_mps=(1.0,), direction_std_rad=(0.1,))
    loc = torch.zeros(1, 8, 3, dtype=_DTYPE)
    loc[..., 0] = 2.5 * torch.arange(1, 9)  # 5 m/s straight ahead: segments of 2.5 m
    faster = noise.perturb(loc, torch.tensor([[2.0, 0.0]], dtype=_DTYPE))
    # segment k (middle at t = 0.5 k - 0.25 s) is longer by 0.5 s * 2 m/s * t / 4 s
    gain = (0.5 * 2.0 * (0.5 * torch.arange(1, 9, dtype=_DTYPE) - 0.25) / 4.0).cumsum(0)
    torch.testing.assert_close(faster[0, :, 0] - loc[0, :, 0], gain)
    assert faster[0, :, 1:].abs().max() == 0
    turned = noise.perturb(loc, torch.tensor([[0.0, 0.1]], dtype=_DTYPE))
    length = math.sqrt(2.5**2 + PF.MIN_SEGMENT_M**2)
    side = (length * 0.1 * (0.5 * torch.arange(1, 9, dtype=_DTYPE) - 0.25) / 4.0).cumsum(0)
    torch.testing.assert_close(turned[0, :, 1], side)  # sideways by length x angle, summed
    torch.testing.assert_close(turned[0, :, 2], 0.1 * torch.arange(1, 9, dtype=_DTYPE) / 8)


def _heading_off_path_rad(sample):
    """How far each segment's direction is from the mean heading of its two poses (rad), per segment."""
    chord = PF.segment_directions(sample)  # [n, 8]
    start = torch.zeros_like(sample[..., :1, 2])
    mid_heading = 0.5 * (torch.cat([start, sample[..., :-1, 2]], -1) + sample[..., 2])
    return wrap_angle(chord - mid_heading).abs()


def test_kinematic_samples_keep_their_headings_on_their_paths():
    loc = _curving_plans(n=64)
    assert float(_heading_off_path_rad(loc).max()) < 1e-12
    turn_only = KinematicNoise(speed_std_mps=(1e-9, 1e-9), direction_std_rad=(0.05, 0.05))
    sample = TrajectoryDistribution(loc, torch.ones_like(loc), noise=turn_only).sample()
    assert float(_heading_off_path_rad(sample).max()) < 0.005
    # with speed offsets too the first-order turn is off by about (speed offset / speed) x turn
    both = KinematicNoise(speed_std_mps=(1.0, 0.5), direction_std_rad=(0.05, 0.05))  # never reverses
    sample = TrajectoryDistribution(loc, torch.ones_like(loc), noise=both).sample()
    assert float(_heading_off_path_rad(sample).max()) < 0.06
    per_pose = TrajectoryDistribution(loc, torch.full_like(loc, 0.135), noise=PerPoseNoise()).sample()
    assert float(_heading_off_path_rad(per_pose).max()) > 0.3


def test_per_pose_is_torchrls_independent_normal():
    loc, scale = torch.randn(3, 8, 3), torch.rand(3, 8, 3) + 0.1
    dist = TrajectoryDistribution(loc, scale)
    reference = torch.distributions.Independent(torch.distributions.Normal(loc, scale), 2)
    action = reference.sample()
    torch.testing.assert_close(dist.log_prob(action), reference.log_prob(action))
    torch.testing.assert_close(dist.entropy(), reference.entropy())
    floored = TrajectoryDistribution(loc, scale, noise=PerPoseNoise(min_std=0.5))
    assert float(floored.std.min()) == 0.5


@pytest.mark.parametrize("noise", [TimeBasisNoise(), KinematicNoise()], ids=repr)
def test_log_prob_is_the_gaussian_density_of_the_coefficients(noise):
    loc = _curving_plans()
    dist = TrajectoryDistribution(loc, torch.ones_like(loc), noise=noise)
    eps = torch.randn(loc.shape[0], noise.num_coefficients, dtype=_DTYPE)
    action = dist.from_noise(eps)
    std = dist.std
    expected = torch.distributions.Normal(torch.zeros_like(std), std).log_prob(std * eps).sum(-1)
    torch.testing.assert_close(dist.log_prob(action), expected)


def test_analytic_kl_matches_monte_carlo_and_vanishes_for_equal_policies():
    loc = _curving_plans(n=2)
    for noise, scale_q in ((TimeBasisNoise(), 1.0), (PerPoseNoise(), 0.7)):
        p = TrajectoryDistribution(loc + 0.2, torch.full_like(loc, 0.5), noise=noise)
        q = TrajectoryDistribution(loc, torch.full_like(loc, scale_q), noise=noise)
        samples = p.sample((20000,))  # [S, 2, 8, 3]
        monte_carlo = (p.log_prob(samples) - q.log_prob(samples)).mean(0)
        analytic = torch.distributions.kl_divergence(p, q)
        torch.testing.assert_close(monte_carlo, analytic, rtol=0.05, atol=0.02)
        assert float(torch.distributions.kl_divergence(q, q).abs().max()) < 1e-9


def test_hold_residual_is_the_move_the_basis_cannot_make():
    noise = TimeBasisNoise(degree=1, x_std_m=(1.0,), y_std_m=(1.0,), heading="held")
    ref = torch.zeros(1, 8, 3, dtype=_DTYPE)
    along = noise.perturb(ref, torch.tensor([[3.0, -1.0]], dtype=_DTYPE))  # in the span: held nothing
    assert float(noise.hold_residual(along, ref).abs().max()) < 1e-12
    bump = ref.clone()
    bump[0, 3, 0] = 1.0  # one pose pushed forward: mostly outside a linear-in-time basis
    residual = noise.hold_residual(bump, ref)[0, :, 0]
    s = torch.arange(1, 9, dtype=_DTYPE) / 8
    projected = (s * (s @ bump[0, :, 0]) / (s @ s))  # least squares onto (t/T)
    torch.testing.assert_close(residual, bump[0, :, 0] - projected)
    heading_only = ref.clone()
    heading_only[0, :, 2] = 0.3  # held rows: all of it is residual
    torch.testing.assert_close(noise.hold_residual(heading_only, ref), heading_only)


def test_speed_only_kinematic_noise_keeps_the_path_and_holds_a_turn():
    both, speed_only = KinematicNoise(), KinematicNoise(explore_direction=False)
    assert (speed_only.num_coefficients, both.num_coefficients) == (2, 4)
    loc = _curving_plans()
    c = torch.tensor([[1.5, -0.5]], dtype=_DTYPE).expand(loc.shape[0], 2)
    # the same speed offsets as the full model with zero direction offsets: the path only stretches
    full = torch.cat([c, torch.zeros_like(c)], dim=1)
    torch.testing.assert_close(speed_only.perturb(loc, c), both.perturb(loc, full))
    torch.testing.assert_close(speed_only.std(loc, torch.ones_like(loc)),
                               torch.tensor([1.0, 0.5], dtype=_DTYPE).expand(loc.shape[0], 2))
    turned = both.perturb(loc, torch.tensor([[0.0, 0.0, 0.05, 0.0]], dtype=_DTYPE).expand(loc.shape[0], 4))
    assert float(speed_only.hold_residual(turned, loc).abs().max()) > 1e-3  # a turn is held, not explored
    assert float(both.hold_residual(turned, loc).abs().max()) < 1e-9
    assert speed_only.config()["explore_direction"] is False


def test_bad_settings_are_refused_by_name():
    with pytest.raises(ValueError, match="unknown noise model 'smooth'"):
        make_noise("smooth")
    with pytest.raises(ValueError, match="speed_std_mps needs one std per time-basis coefficient"):
        KinematicNoise(degree=3, speed_std_mps=(1.0,))
    with pytest.raises(ValueError, match="x_std_m must hold finite stds > 0"):
        TimeBasisNoise(x_std_m=(1.0, float("nan")))
    with pytest.raises(ValueError, match="heading must be one of"):
        TimeBasisNoise(heading="free")
    with pytest.raises(ValueError, match="explore_direction must be True or False"):
        KinematicNoise(explore_direction="no")
    with pytest.raises(ValueError, match=r"smoothing_std must be a finite std >= 0 \(0: no smoothing"):
        KinematicNoise(smoothing_std=-0.1)
    with pytest.raises(ValueError, match=r"smoothing_degree: a polynomial fit of 8 poses needs a degree in"):
        KinematicNoise(smoothing_std=0.5, smoothing_degree=0)
    with pytest.raises(ValueError, match="got unexpected settings"):
        make_noise("kinematic", x_std_m=(1.0, 1.0))
    with pytest.raises(ValueError, match=r"trajectories must be \[\*R, 8, 3\]"):
        KinematicNoise().perturb(torch.zeros(2, 6, 3), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="loc and scale of one shape"):
        TrajectoryDistribution(torch.zeros(2, 8, 3), torch.ones(2, 8, 2))

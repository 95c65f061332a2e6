"""ResidualPlanner: starts as its planner, trains only its head, moves plans in the noise basis."""

import copy

import pytest
import torch
from torch import nn

from explorevla_rl import schema
from explorevla_rl.policies import KinematicNoise, ResidualPlanner, make_trajectory_actor
from explorevla_rl.training.grpo import train_grpo
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.model import UnifiedModel
from tests.training.test_grpo import _config, _eval, _scenes, progress_reward, smoothness_reward

HW = (16, 16)
SPEED_ONLY = KinematicNoise(explore_direction=False)


def _unified(privileged=False):
    torch.manual_seed(0)
    cfg = ModelConfig(tokenizer=TokenizerConfig(image_hw=HW, codebook_size=16), dim=16, num_layers=1,
                      num_heads=2, privileged_agents=privileged)
    return UnifiedModel(cfg)


def _inputs(n=3, state_dim=schema.STATE_DIM):
    g = torch.Generator().manual_seed(0)
    image = torch.randint(0, 256, (n, 2, 3, *HW), dtype=torch.uint8, generator=g)
    return image, torch.randn(n, state_dim, generator=g), torch.randint(0, 4, (n,), generator=g)


def test_it_starts_as_the_planner_and_only_its_head_trains():
    model = _unified()
    residual = ResidualPlanner(model, SPEED_ONLY)
    image, state, command = _inputs()
    torch.testing.assert_close(residual.plan(image, state, command), model.plan(image, state, command))
    trainable = {n for n, p in residual.named_parameters() if p.requires_grad}
    assert trainable == {"head.0.weight", "head.0.bias", "head.2.weight", "head.2.bias"}
    residual.train()
    assert not residual.planner.training  # the frozen planner stays in eval mode


def test_the_head_moves_the_plan_along_its_basis_and_gets_the_gradient():
    model = _unified()
    residual = ResidualPlanner(model, SPEED_ONLY)
    image, state, command = _inputs()
    with torch.no_grad():
        residual.head[-1].bias.copy_(torch.tensor([1.5, -0.5]))
    loc, _ = residual.plan(image, state, command)
    base, _ = model.plan(image, state, command)
    stds = torch.tensor(SPEED_ONLY.speed_std_mps)  # the head speaks in exploration stds
    expected = SPEED_ONLY.perturb(base, (torch.tensor([[1.5, -0.5]]) * stds).expand(3, 2))
    torch.testing.assert_close(loc, expected)
    held = SPEED_ONLY.hold_residual(loc.detach(), base)
    assert float(held.abs().max()) < 1e-4  # a pure speed change of the plan
    loc[..., 0].sum().backward()
    assert residual.head[-1].bias.grad is not None and residual.head[-1].bias.grad[0] > 0
    assert all(p.grad is None for p in residual.planner.parameters())


def test_a_privileged_planner_gives_the_head_the_agents_too():
    residual = ResidualPlanner(_unified(privileged=True), SPEED_ONLY)
    assert schema.reads_privileged_agents(residual) and residual.config.privileged_agents
    assert residual.head[0].in_features == schema.STATE_DIM + schema.PRIVILEGED_AGENTS_DIM
    assert schema.PRIVILEGED_AGENTS_KEY in make_trajectory_actor(residual, noise=SPEED_ONLY).in_keys


class _Turning(nn.Module):
    """A planner whose plan curves left by ``state[:, 1]`` metres at the horizon, whatever the state says."""

    def plan(self, image, state, command):
        loc = torch.zeros(state.shape[0], schema.NUM_POSES, 3)
        loc[..., 0] = torch.arange(1.0, schema.NUM_POSES + 1) * 2.0
        loc[..., 1] = state[:, 1:2] * torch.linspace(0, 1, schema.NUM_POSES) ** 2
        return loc, torch.zeros_like(loc)


def test_a_head_that_reads_the_plan_corrects_scenes_with_one_state_differently():
    residual = ResidualPlanner(_Turning(), KinematicNoise(), reads_plan=True)
    assert residual.head[0].in_features == schema.STATE_DIM + schema.NUM_POSES * 3
    image, state, command = _inputs(2)
    state[:, 1] = torch.tensor([0.0, 4.0])  # a straight plan and one 4 m to the left
    base, _ = residual.planner.plan(image, state, command)
    torch.testing.assert_close(residual.plan(image, state, command)[0], base)  # starts as its planner
    with torch.no_grad():  # the direction coefficients follow the plan's final lateral offset
        residual.head[0].weight.zero_()
        residual.head[0].bias.zero_()
        final_y = schema.STATE_DIM + (schema.NUM_POSES - 1) * 3 + 1  # the input holding y_P / 4 m
        residual.head[0].weight[0, final_y] = 1.0
        residual.head[-1].weight.zero_()
        residual.head[-1].weight[2:, 0] = 1.0
    loc, _ = residual.plan(image, state, command)
    moved = (loc.detach() - base)[..., 1].abs().amax(-1)  # [2] metres moved sideways
    assert float(moved[0]) < 1e-6 < float(moved[1])  # the straight plan is left alone, the turn is not


class _Seen(nn.Module):
    """A stand-in perception: says there is an agent ``distance_m`` ahead, whatever the frames show."""

    def __init__(self, distance_m):
        super().__init__()
        self.distance_m = distance_m
        self.weight = nn.Parameter(torch.ones(1))  # frozen by the residual planner
        self.calls = []

    def forward(self, image, state):
        self.calls.append(tuple(state.shape))
        agents = torch.zeros(state.shape[0], schema.PRIVILEGED_AGENTS_DIM)
        agents[:, 0] = torch.as_tensor(self.distance_m, dtype=torch.float32)
        return agents * self.weight


def test_a_head_with_perception_reads_what_it_sees_and_keeps_it_frozen():
    seen = _Seen(10.0)
    residual = ResidualPlanner(_unified(), SPEED_ONLY, perception=seen)
    assert residual.head[0].in_features == schema.STATE_DIM + schema.PRIVILEGED_AGENTS_DIM
    assert not schema.reads_privileged_agents(residual)  # camera-only: the env's true agents are not read
    image, state, command = _inputs(2)
    base, _ = residual.planner.plan(image, state, command)
    torch.testing.assert_close(residual.plan(image, state, command)[0], base)  # starts as its planner
    assert seen.calls == [(2, schema.STATE_DIM)]  # it reads the ego status only
    with torch.no_grad():  # the speed offset follows the perceived distance (an input scaled by 60 m)
        residual.head[0].weight.zero_()
        residual.head[0].bias.zero_()
        residual.head[0].weight[0, schema.STATE_DIM] = 1.0
        residual.head[-1].weight.zero_()
        residual.head[-1].weight[0, 0] = 1.0
    near, _ = residual.plan(image, state, command)
    seen.distance_m = 50.0
    far, _ = residual.plan(image, state, command)
    assert bool((far[:, -1, 0] > near[:, -1, 0] + 0.1).all())  # a far agent: faster
    residual.train()
    assert not seen.training and not seen.weight.requires_grad
    trainable = {n for n, p in residual.named_parameters() if p.requires_grad}
    assert trainable == {"head.0.weight", "head.0.bias", "head.2.weight", "head.2.bias"}


def test_bad_planners_and_settings_are_refused():
    with pytest.raises(TypeError, match=r"has no plan\(image, state, command\)"):
        ResidualPlanner(nn.Linear(2, 2), SPEED_ONLY)
    with pytest.raises(ValueError, match="hidden=0 must be >= 1"):
        ResidualPlanner(_unified(), SPEED_ONLY, hidden=0)
    with pytest.raises(ValueError, match="already reads the true agents; give perception= to a camera-only"):
        ResidualPlanner(_unified(privileged=True), SPEED_ONLY, perception=_Seen(10.0))
    odd = _unified()
    odd.config = ModelConfig(tokenizer=odd.config.tokenizer, dim=16, num_layers=1, num_heads=2, state_dim=5)
    with pytest.raises(ValueError, match="reads a state of 5 features; the residual head knows the scales"):
        ResidualPlanner(odd, SPEED_ONLY)
    class Short(nn.Module):
        def plan(self, image, state, command):
            return torch.zeros(state.shape[0], 4, 3), torch.zeros(state.shape[0], 4, 3)
    with pytest.raises(ValueError, match="planned 4 poses; a head that reads the plan reads 8"):
        ResidualPlanner(Short(), SPEED_ONLY, reads_plan=True).plan(*_inputs(2))


def test_grpo_trains_the_head_towards_the_toy_reward(tmp_path):
    residual = ResidualPlanner(_unified(), SPEED_ONLY)
    actor = make_trajectory_actor(residual, noise=SPEED_ONLY)
    reference = copy.deepcopy(actor).requires_grad_(False)
    config = _config(tmp_path, steps=8, checkpoint_every=0, noise="kinematic",
                     noise_settings={"explore_direction": False}, hold_coef=0.0, kl_coef=0.0,
                     advantage_scale="batch", stage1_checkpoint=str(tmp_path / "none"))
    summary = train_grpo(config, scenes=_scenes(), reward=[progress_reward], eval_fn=_eval, actor=actor,
                         reference_actor=reference)
    history = summary["history"]
    assert history[-1]["reward/total"] > history[0]["reward/total"]
    assert all(p.grad is None or not p.requires_grad for p in residual.planner.parameters())


def test_grpo_learns_to_smooth_a_jittery_plan_along_the_smoothing_coefficient(tmp_path):
    # tiny speed stds: the smoothing step decides the toy reward (minus the squared second difference of x)
    noise = KinematicNoise(explore_direction=False, speed_std_mps=(0.01, 0.01), smoothing_std=0.5)
    residual = ResidualPlanner(_unified(), noise)
    image, state, command = _inputs()
    base, _ = residual.planner.plan(image, state, command)
    jitter = noise.basis(base)[..., -1].norm(dim=-1)  # [3]: the untrained planner's plan is far from smooth
    assert float(jitter.min()) > 0.1
    actor = make_trajectory_actor(residual, noise=noise)
    reference = copy.deepcopy(actor).requires_grad_(False)
    config = _config(tmp_path, steps=8, checkpoint_every=0, noise="kinematic",
                     noise_settings={"explore_direction": False, "speed_std_mps": (0.01, 0.01),
                                     "smoothing_std": 0.5}, hold_coef=0.0, kl_coef=0.0,
                     advantage_scale="batch", stage1_checkpoint=str(tmp_path / "none"))
    summary = train_grpo(config, scenes=_scenes(), reward=[smoothness_reward], eval_fn=_eval, actor=actor,
                         reference_actor=reference)
    history = summary["history"]
    assert history[-1]["reward/total"] > 0.5 * history[0]["reward/total"]  # rewards are < 0: halved at least
    assert float(residual.head[-1].bias[-1]) > 0.05  # the head steps towards the fit: smoother plans

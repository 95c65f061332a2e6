"""ProbeSet: the same policy gives the same numbers, another policy other numbers; normalizers stay."""

import pytest
import torch
from policies._tiny import TinyPlanner
from tensordict import TensorDict

from explorevla_rl.policies import make_trajectory_actor
from explorevla_rl.policies.noise import KinematicNoise
from explorevla_rl.rewards import RewardModule
from explorevla_rl.scenes.scene import Scene, stack_scenes
from explorevla_rl.training.probe import ProbeSet


def forward_progress(td, scenes):
    """Toy quality: metres covered by the last pose (higher is better)."""
    return td["action"][:, -1, 0]


forward_progress.name = forward_progress.quality_entry = "progress"


class CountingNormalizer:
    training = True

    def __init__(self):
        self.calls = 0


class NormalizedTerm:
    """A term holding a normalizer, as the exploration bonus does; counts calls made in training mode."""

    name = "bonus"

    def __init__(self):
        self.normalizer = CountingNormalizer()

    def __call__(self, td, scenes):
        if self.normalizer.training:
            self.normalizer.calls += 1
        return torch.zeros(td.shape[0])


def _probe(reward, group_size=4):
    scenes = stack_scenes([Scene.blank(token=f"s{i}", image_hw=(8, 8)) for i in range(3)])
    return ProbeSet(scenes, reward, group_size=group_size, seed=5)


def test_same_policy_same_numbers_and_the_numbers_follow_the_policy():
    torch.manual_seed(0)
    actor = make_trajectory_actor(TinyPlanner(), noise=KinematicNoise())
    probe = _probe(RewardModule([forward_progress]))
    first = probe(actor)
    torch.manual_seed(123)  # the global RNG does not matter
    assert probe(actor) == first
    assert first["probe/reward_best_of_group"] >= first["probe/reward"]
    plan = actor(TensorDict(probe.plan_obs.to_dict(), batch_size=[3]).clone())
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05)
    moved = probe(actor)
    assert moved["probe/plan_quality"] != first["probe/plan_quality"]
    assert plan.batch_size == torch.Size([3])


def test_a_probe_does_not_move_running_normalizers_and_restores_modes():
    term = NormalizedTerm()
    probe = _probe(RewardModule([forward_progress, term], weights=[1.0, 0.0]))
    actor = make_trajectory_actor(TinyPlanner())
    actor.train()
    probe(actor)
    assert term.normalizer.calls == 0 and term.normalizer.training and actor.training


def test_bad_group_size():
    with pytest.raises(ValueError, match="group_size must be >= 1"):
        _probe(None, group_size=0)

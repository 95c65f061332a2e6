import importlib.metadata

import pytest
import torch
from envs.factories import tiny_scenes
from tensordict import TensorDict

from explorevla_rl.rewards import ENTRY_POINT_GROUP, RewardModule, available_reward_terms, load_reward_term
from explorevla_rl.rewards.gate import SafetyGatedReward


def test_dotted_paths_both_spellings():
    q = lambda td, scenes: td["q"]  # noqa: E731
    q.name = "q"
    b = lambda td, scenes: td["q"] * 0 + 1  # noqa: E731
    b.name = "b"
    for spec in ("explorevla_rl.rewards.gate:SafetyGatedReward", "safety_gated",
                 "explorevla_rl.rewards.gate.SafetyGatedReward"):
        term = load_reward_term(spec, quality=q, bonus=b, delta=0.5)
        assert isinstance(term, SafetyGatedReward) and term.delta == 0.5


@pytest.mark.parametrize("spec, error, match", [
    ("nope", LookupError, "no reward term named 'nope'.*known names"),
    ("no_such_pkg.mod:Term", ImportError, "cannot import module 'no_such_pkg.mod'"),
    ("explorevla_rl.rewards.gate:Missing", ImportError, "has no attribute 'Missing'"),
    ("explorevla_rl.rewards.gate:GATE", ImportError, "has no attribute"),
    ("explorevla_rl.rewards.functional:torch", TypeError, "neither a class, a factory nor a callable"),
])
def test_bad_specs(spec, error, match):
    with pytest.raises(error, match=match):
        load_reward_term(spec)


def test_installed_plugin_is_found_by_entry_point_name(installed_plugin):
    names = [ep.name for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)]
    assert "lane_centering" in names and "lane_centering" in available_reward_terms()
    term = load_reward_term("lane_centering", scale_m=2.0)
    assert term.name == "lane_centering" and term.scale_m == 2.0

    scenes = tiny_scenes(2)
    scenes.centerline[:, 1, 0] = 50.0  # a centerline along the x axis through the ego (at the origin)
    action = torch.zeros(2, 8, 3)
    action[1, :, 1] = 2.0  # 2 m to the left
    out = RewardModule([term])(TensorDict(action=action, batch_size=[2]), scenes)
    torch.testing.assert_close(out["reward_terms", "lane_centering"], torch.tensor([1.0, torch.e ** -1]))

from typing import ClassVar

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Unbounded

from explorevla_rl.rewards.base import RewardTerm
from explorevla_rl.rewards.gate import SafetyGatedReward
from explorevla_rl.rewards.module import RewardModule


class Const:
    def __init__(self, name, value):
        self.name, self.value = name, value

    def __call__(self, td, scenes):
        return torch.full((td.shape[0],), float(self.value))


class WithExtras(RewardTerm):
    name = "main"
    extra_outputs: ClassVar[dict] = {"flag": torch.bool, "invalid": torch.bool}

    def evaluate(self, td, scenes):
        n = td.shape[0]
        return TensorDict(main=torch.arange(n).float(), flag=torch.ones(n, dtype=torch.bool),
                          invalid=torch.arange(n) == 0, batch_size=[n])


def td_of(n, action=None):
    return TensorDict(action=torch.zeros(n, 8, 3) if action is None else action, batch_size=[n])


def test_weighted_sum_and_terms_written():
    out = RewardModule([Const("a", 1.0), Const("b", 3.0)], weights=[2.0, -0.5])(td_of(4), None)
    assert out["reward"].shape == (4, 1) and out["reward"].dtype == torch.float32
    torch.testing.assert_close(out["reward"], torch.full((4, 1), 0.5))
    assert out["reward_terms", "a"].tolist() == [1.0] * 4 and out["reward_terms", "b"].tolist() == [3.0] * 4
    assert not out["reward_terms", "gate_open"].any() and not out["reward_terms", "invalid"].any()


def test_extras_of_a_term_are_kept_and_its_invalid_wins():
    out = RewardModule([WithExtras()])(td_of(3), None)
    assert out["reward_terms", "flag"].all()
    assert out["reward_terms", "invalid"].tolist() == [True, False, False]
    assert out["reward"].squeeze(-1).tolist() == [0.0, 1.0, 2.0]


def test_gate_open_comes_from_the_gated_term():
    q = Const("q", 0.95)
    gated = SafetyGatedReward(quality=q, bonus=Const("b", 1.0))
    out = RewardModule([gated])(td_of(2), None)
    assert out["reward_terms", "gate_open"].all()
    torch.testing.assert_close(out["reward"].squeeze(-1), torch.full((2,), 1.45))


def test_non_finite_actions_get_zero_reward_whatever_the_terms():
    action = torch.zeros(3, 8, 3)
    action[1, 0, 2] = float("-inf")
    out = RewardModule([Const("a", 5.0)])(td_of(3, action), None)
    assert out["reward"].squeeze(-1).tolist() == [5.0, 0.0, 5.0]
    assert out["reward_terms", "invalid"].tolist() == [False, True, False]


class Quality(Const):
    quality_entry = "q"

    def __init__(self, value):
        super().__init__("q", value)


class Bonus(Const):
    bonus_entry = "b"

    def __init__(self, value):
        super().__init__("b", value)


def test_parts_are_the_weighted_quality_and_bonus_entries():
    module = RewardModule([Quality(0.8), Bonus(0.25), Const("comfort", 1.0)], weights=[2.0, 0.5, 1.0])
    parts = module.parts(module(td_of(2), None)["reward_terms"])
    torch.testing.assert_close(parts.quality, torch.full((2,), 1.6))
    torch.testing.assert_close(parts.bonus, torch.full((2,), 0.125))
    gated = RewardModule([SafetyGatedReward(quality=Quality(0.95), bonus=Bonus(0.2), delta=0.9, weight=0.5)])
    parts = gated.parts(gated(td_of(2), None)["reward_terms"])  # the gated term's quality and contribution
    torch.testing.assert_close(parts.quality, torch.full((2,), 0.95))
    torch.testing.assert_close(parts.bonus, torch.full((2,), 0.1))
    comfort_only = RewardModule([Const("comfort", 1.0)])
    assert comfort_only.parts(comfort_only(td_of(2), None)["reward_terms"]) == (None, None)


def test_a_part_entry_must_be_one_of_the_terms_entries():
    bad = Const("a", 1.0)
    bad.quality_entry = "pdms"
    with pytest.raises(ValueError, match=r"quality_entry='pdms', which is not one of its entries \['a'\]"):
        RewardModule([bad])


def test_specs_match_output():
    module = RewardModule([WithExtras(), Const("a", 1.0)])
    reward, terms = module.reward_spec((3,)), module.terms_spec((3,))
    out = module(td_of(3), None)
    assert reward.is_in(out.select("reward")) and terms.is_in(out["reward_terms"])
    assert list(reward.keys()) == ["reward"] and isinstance(reward["reward"], Unbounded)
    assert isinstance(terms["flag"], Categorical)
    assert set(terms.keys()) == set(out["reward_terms"].keys())


@pytest.mark.parametrize("terms, weights, match", [
    ([], None, "at least one reward term"),
    ([Const("a", 1), Const("a", 2)], None, "'a' is written by both"),
    ([Const("a", 1)], [1.0, 2.0], "1 terms but 2 weights"),
    ([lambda td, s: td], None, "has no `name`"),
])
def test_bad_compositions(terms, weights, match):
    with pytest.raises((ValueError, TypeError), match=match):
        RewardModule(terms, weights=weights)


@pytest.mark.parametrize("value, match", [(torch.zeros(2, 1), r"shape \(2, 1\), expected \(2,\)"),
                                          ([0.0, 1.0], "returned list")])
def test_bad_term_output(value, match):
    bad = lambda td, scenes: value  # noqa: E731
    bad.name = "bad"
    with pytest.raises((ValueError, TypeError), match=match):
        RewardModule([bad])(td_of(2), None)

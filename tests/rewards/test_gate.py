import pytest
import torch
from tensordict import TensorDict

from explorevla_rl import defaults
from explorevla_rl.rewards.functional import safety_gate, safety_gated_reward
from explorevla_rl.rewards.gate import SafetyGatedReward


class Column:
    """Test term: returns the td entry of its name."""

    def __init__(self, name):
        self.name = name

    def __call__(self, td, scenes):
        return td[self.name]


def test_equation_7_exactly():
    q = torch.tensor([0.0, 0.5, 0.9, 0.9000001, 0.95, 1.0], dtype=torch.float64)
    b = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.4, 0.2], dtype=torch.float64)
    r = safety_gated_reward(q, b, delta=0.9, weight=0.5)
    expected = torch.tensor([0.0, 0.5, 0.9, 0.9000001 + 0.5, 0.95 + 0.2, 1.0 + 0.1], dtype=torch.float64)
    assert torch.equal(r, expected)  # Q == delta stays shut: strict inequality
    assert safety_gate(q, delta=0.9).tolist() == [False, False, False, True, True, True]


def test_shut_gate_blocks_a_nan_bonus():
    q = torch.tensor([0.2, 0.95])
    r = safety_gated_reward(q, torch.tensor([float("nan"), 0.0]), delta=0.9, weight=0.5)
    assert torch.equal(r, q)


def test_defaults_are_the_papers():
    gated = SafetyGatedReward(quality=Column("q"), bonus=Column("b"))
    assert (gated.delta, gated.weight) == (defaults.SAFETY_DELTA, defaults.BONUS_WEIGHT)


def test_term_reports_parts_and_contribution():
    td = TensorDict(q=torch.tensor([0.95, 0.5, 1.0]), b=torch.tensor([0.4, 1.0, 0.0]), batch_size=[3])
    gated = SafetyGatedReward(quality=Column("q"), bonus=Column("b"), delta=0.9, weight=0.5)
    out = gated.evaluate(td, None)
    expected = {"q", "b", "safety_gated", "gate_open", "bonus_contribution"}
    assert set(out.keys()) == set(gated.outputs()) == expected
    torch.testing.assert_close(out["safety_gated"], torch.tensor([1.15, 0.5, 1.0]))
    assert out["gate_open"].tolist() == [True, False, True]
    torch.testing.assert_close(out["bonus_contribution"], torch.tensor([0.2, 0.0, 0.0]))
    torch.testing.assert_close(out["safety_gated"], out["q"] + out["bonus_contribution"])


def test_name_clash_between_parts_is_an_error():
    with pytest.raises(ValueError, match="'x' is written by more than one part"):
        SafetyGatedReward(quality=Column("x"), bonus=Column("x"))

"""`GroupMean`: a term's value averaged over each group, its other entries and parts passed through."""

from __future__ import annotations

from typing import ClassVar

import pytest
import torch
from tensordict import TensorDict

from explorevla_rl.rewards import GroupMean, RewardModule, RewardTerm, SafetyGatedReward


class _Bonus(RewardTerm):
    """A bonus with an extra entry, as `ExplorationBonus` has (its raw signal)."""

    name = "bonus"
    bonus_entry = "bonus"
    extra_outputs: ClassVar[dict[str, torch.dtype]] = {"entropy": torch.float32}

    def evaluate(self, td, scenes):
        return TensorDict({"bonus": td["b"], "entropy": 10 * td["b"]}, batch_size=td.shape[:1])


def _td(b, groups, q=None):
    values = {"b": torch.tensor(b), "group_id": torch.tensor(groups)}
    if q is not None:
        values["q"] = torch.tensor(q)
    return TensorDict(values, batch_size=[len(b)])


def test_each_row_gets_its_groups_mean_and_the_extras_pass_through():
    td = _td([0.1, 0.5, 0.3, 0.9, 0.0, 0.0], [0, 0, 0, 4, 4, 4])
    out = GroupMean(_Bonus()).evaluate(td, None)
    assert torch.allclose(out["bonus"], torch.tensor([0.3, 0.3, 0.3, 0.3, 0.3, 0.3]))
    assert torch.allclose(out["entropy"], 10 * td["b"])  # the raw signal stays per row
    td = _td([0.1, 0.5, 0.3, 0.9], [0, 0, 1, 1])
    assert torch.allclose(GroupMean(_Bonus())(td, None), torch.tensor([0.3, 0.3, 0.6, 0.6]))


def test_it_keeps_the_terms_name_outputs_and_parts():
    wrapped = GroupMean(_Bonus())
    assert wrapped.name == "bonus" and wrapped.outputs() == _Bonus().outputs()
    assert (wrapped.quality_entry, wrapped.bonus_entry) == (None, "bonus")


def test_behind_the_gate_the_level_still_pays_for_crossing_it():
    q = lambda td, scenes: td["q"]  # noqa: E731
    q.name = "pdms"
    gated = SafetyGatedReward(quality=q, bonus=GroupMean(_Bonus()), delta=0.9, weight=0.5)
    td = _td([0.0, 0.4, 0.2, 0.2], [0, 0, 1, 1], q=[0.95, 0.85, 0.95, 0.95])
    out = RewardModule([gated])(td, None)
    # group 0: mean bonus 0.2, only the first row above the gate; group 1: mean 0.2 on both
    assert torch.allclose(out["reward"].flatten(), torch.tensor([1.05, 0.85, 1.05, 1.05]))


def test_rows_not_laid_out_in_groups_are_refused():
    td = _td([0.1, 0.5, 0.3], [0, 0, 1])  # groups of 2 and 1
    with pytest.raises(ValueError, match="group_id"):
        GroupMean(_Bonus()).evaluate(td, None)

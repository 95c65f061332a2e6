import pytest
import torch
from tensordict import TensorDict

from explorevla_rl.rewards.base import group_size_of


@pytest.mark.parametrize("gid, g", [
    ([0, 0, 0, 1, 1, 1], 3),
    ([5, 5, 2, 2, 9, 9], 2),
    ([4, 4, 4, 4], 4),
    ([0, 1, 2], 1),
    ([0, 0, 1, 1, 0, 0], 2),  # an id reused by a later, non-adjacent group is fine
])
def test_group_size_of(gid, g):
    td = TensorDict(group_id=torch.tensor(gid), batch_size=[len(gid)])
    assert group_size_of(td) == g


def test_group_size_without_group_id_is_one():
    assert group_size_of(TensorDict(batch_size=[4])) == 1
    assert group_size_of(TensorDict(group_id=torch.zeros(0, dtype=torch.int64), batch_size=[0])) == 1


@pytest.mark.parametrize("gid, runs", [
    ([0, 0, 1, 1, 1, 1], r"\[2, 4\]"),  # unequal groups
    ([3, 3, 3, 7, 7, 7, 3], r"\[3, 3, 1\]"),  # a group cut short
])
def test_group_size_of_refuses_a_wrong_layout(gid, runs):
    td = TensorDict(group_id=torch.tensor(gid), batch_size=[len(gid)])
    with pytest.raises(ValueError, match=rf"'group_id' lays the {len(gid)} rows out in runs of {runs} rows.*"
                                         r"adjacent and every group the same size"):
        group_size_of(td)


def test_interleaved_groups_read_as_groups_of_one():
    # without the expected G the ids alone cannot tell [0, 1, 0, 1] from four one-row groups; the GRPO
    # loop, which knows G, refuses it (tests/training/test_grpo.py)
    assert group_size_of(TensorDict(group_id=torch.tensor([0, 1, 0, 1]), batch_size=[4])) == 1

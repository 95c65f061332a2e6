import pytest
import torch
from tensordict import TensorDict

from explorevla_rl.rewards.base import group_size_of


@pytest.mark.parametrize("gid, g", [
    ([0, 0, 0, 1, 1, 1], 3),
    ([5, 5, 2, 2, 9, 9], 2),
    ([4, 4, 4, 4], 4),
    ([0, 1, 2], 1),
    ([0, 0, 1, 1, 1, 1], 1),  # unequal groups
    ([0, 0, 1, 1, 0, 0], 2),  # an id reused by a later, non-adjacent group is fine
])
def test_group_size_of(gid, g):
    td = TensorDict(group_id=torch.tensor(gid), batch_size=[len(gid)])
    assert group_size_of(td) == g


def test_group_size_without_group_id_is_one():
    assert group_size_of(TensorDict(batch_size=[4])) == 1

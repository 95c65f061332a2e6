"""GroupRelativeAdvantage on TensorDicts: keys, shapes, counts, errors."""

import pytest
import torch
from tensordict import TensorDict

from explorevla_rl.losses import GroupRelativeAdvantage, functional


def _batch():
    rewards = torch.tensor([[0.2], [0.6], [0.9], [0.9], [0.0], [1.0]])  # [N, 1] as the env writes them
    group_ids = torch.tensor([4, 4, 2, 2, 0, 0])
    return TensorDict({("next", "reward"): rewards, "group_id": group_ids}, batch_size=[6])


@pytest.mark.parametrize("scale", functional.ADVANTAGE_SCALES)
def test_writes_advantage_like_functional(scale):
    td = GroupRelativeAdvantage(scale=scale)(_batch())
    expected = functional.group_advantages(_batch()[("next", "reward")], _batch()["group_id"], scale=scale)
    assert td["advantage"].shape == (6,) and td["advantage"].dtype == torch.float32
    assert torch.equal(td["advantage"], expected.advantage)
    assert td["zero_variance_group"].tolist() == [False, False, True, True, False, False]


def test_hand_values_and_count():
    module = GroupRelativeAdvantage(scale="group", eps=0.0)
    td = module(_batch())
    s1, s2 = torch.tensor([0.2, 0.6]).std(), torch.tensor([0.0, 1.0]).std()
    expected = torch.stack([-0.2 / s1, 0.2 / s1, torch.tensor(0.0), torch.tensor(0.0), -0.5 / s2, 0.5 / s2])
    assert torch.allclose(td["advantage"], expected, atol=1e-6)
    assert module.count_zero_variance_groups(td) == 1


def test_custom_keys_and_batch_shape():
    td = _batch().reshape(3, 2)
    td.rename_key_(("next", "reward"), ("scores", "total"))
    module = GroupRelativeAdvantage(scale="none", reward_key=("scores", "total"), group_key="group_id",
                                    advantage_key=("grpo", "advantage"), zero_variance_key=("grpo", "flat"))
    out = module(td)
    assert out[("grpo", "advantage")].shape == (3, 2)
    assert out[("grpo", "advantage")].reshape(-1).tolist() == pytest.approx([-0.2, 0.2, 0.0, 0.0, -0.5, 0.5])
    assert module.in_keys == [("scores", "total"), "group_id"]
    assert module.count_zero_variance_groups(out) == 1


def test_errors():
    with pytest.raises(ValueError, match="scale must be one of"):
        GroupRelativeAdvantage(scale="rank")
    with pytest.raises(KeyError, match="group_id"):
        GroupRelativeAdvantage()(_batch().exclude("group_id"))
    bad = _batch()
    bad[("next", "reward")] = torch.zeros(6, 2)
    with pytest.raises(ValueError, match="has shape"):
        GroupRelativeAdvantage()(bad)

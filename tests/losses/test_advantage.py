"""GroupRelativeAdvantage on TensorDicts: keys, shapes, counts, errors, and TorchRL's PPO loss reading it."""

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import ClipPPOLoss

from explorevla_rl.losses import GroupRelativeAdvantage, GRPOLoss, functional
from explorevla_rl.policies import make_trajectory_actor


def _batch():
    rewards = torch.tensor([[0.2], [0.6], [0.9], [0.9], [0.0], [1.0]])  # [N, 1] as the env writes them
    group_ids = torch.tensor([4, 4, 2, 2, 0, 0])
    return TensorDict({("next", "reward"): rewards, "group_id": group_ids}, batch_size=[6])


@pytest.mark.parametrize("scale", functional.ADVANTAGE_SCALES)
def test_writes_advantage_like_functional(scale):
    td = GroupRelativeAdvantage(scale=scale)(_batch())
    expected = functional.group_advantages(_batch()[("next", "reward")], _batch()["group_id"], scale=scale)
    assert td["advantage"].shape == (6, 1) and td["advantage"].dtype == torch.float32  # the reward's shape
    assert torch.equal(td["advantage"].squeeze(-1), expected.advantage)
    assert td["zero_variance_group"].tolist() == [False, False, True, True, False, False]


def test_hand_values_and_count():
    module = GroupRelativeAdvantage(scale="group", eps=0.0)
    td = module(_batch())
    s1, s2 = torch.tensor([0.2, 0.6]).std(), torch.tensor([0.0, 1.0]).std()
    expected = torch.stack([-0.2 / s1, 0.2 / s1, torch.tensor(0.0), torch.tensor(0.0), -0.5 / s2, 0.5 / s2])
    assert torch.allclose(td["advantage"].squeeze(-1), expected, atol=1e-6)
    assert module.count_zero_variance_groups(td) == 1


def test_custom_keys_and_batch_shape():
    td = _batch().reshape(3, 2)
    td.rename_key_(("next", "reward"), ("scores", "total"))
    module = GroupRelativeAdvantage(scale="none", reward_key=("scores", "total"), group_key="group_id",
                                    advantage_key=("grpo", "advantage"), zero_variance_key=("grpo", "flat"))
    out = module(td)
    assert out[("grpo", "advantage")].shape == (3, 2, 1)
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


def test_a_reward_without_the_trailing_one_gives_an_advantage_without_it():
    td = _batch()
    td[("next", "reward")] = td[("next", "reward")].squeeze(-1)  # [N]
    assert GroupRelativeAdvantage()(td)["advantage"].shape == (6,)


class _Planner(nn.Module):
    def __init__(self):
        super().__init__()
        self.head = nn.Linear(8, 24)

    def plan(self, image, state, command):
        return self.head(state).view(-1, 8, 3), torch.full((state.shape[0], 8, 3), -1.0)


def test_torchrl_clip_ppo_loss_reads_the_advantage_as_grpo_loss_does():
    torch.manual_seed(0)
    actor = make_trajectory_actor(_Planner())
    td = TensorDict({("observation", "image"): torch.zeros(6, 2, 3, 8, 8, dtype=torch.uint8),
                     ("observation", "state"): torch.randn(6, 8),
                     ("observation", "command"): torch.ones(6, dtype=torch.int64),
                     ("next", "reward"): torch.tensor([[1.0], [0.0], [0.5], [0.2], [0.9], [0.4]]),
                     "group_id": torch.tensor([0, 0, 1, 1, 2, 2])}, batch_size=[6])
    with torch.no_grad():
        td = actor(td)  # samples "action" and its "action_log_prob" as a collector does
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))  # one update later: ratios differ from 1, some clipped
    td = GroupRelativeAdvantage()(td)
    ppo = ClipPPOLoss(actor, critic_network=None, clip_epsilon=0.1, entropy_bonus=False)
    ppo.set_keys(sample_log_prob="action_log_prob")
    ppo_out = ppo(td.clone())
    grpo_out = GRPOLoss(actor, clip_epsilon=0.1, kl_coef=0.0)(td.clone())
    assert float(grpo_out["clip_fraction"]) > 0
    torch.testing.assert_close(ppo_out["loss_objective"], grpo_out["loss_objective"])
    flat = td.clone()
    flat["advantage"] = flat["advantage"].squeeze(-1)  # what the module wrote before: [N]
    with pytest.raises(ValueError, match="would broadcast"):
        ppo(flat)

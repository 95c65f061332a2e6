import re

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from envs.factories import NegL2ToExpert, tiny_scenes
from explorevla_rl import schema
from explorevla_rl.envs import PADDING_KEY, SceneReplayEnv, ScenesExhausted
from explorevla_rl.envs.baseline_policies import ConstantVelocityPolicy, ExpertPolicy
from explorevla_rl.rewards import RewardModule


def make_env(num_scenes=2, group_size=3, **kwargs):
    return SceneReplayEnv(tiny_scenes(5), reward=RewardModule([NegL2ToExpert()]), num_scenes=num_scenes,
                          group_size=group_size, **kwargs)


def test_reset_keys_shapes_and_values():
    env = make_env(seed=0)
    td = env.reset()
    assert td.batch_size == torch.Size([6])
    image = td[schema.IMAGE_KEY]
    assert image.shape == (6, 2, 3, 4, 6) and image.dtype == torch.uint8
    assert td[schema.STATE_KEY].shape == (6, schema.STATE_DIM) and td[schema.STATE_KEY].dtype == torch.float32
    idx = td[schema.SCENE_INDEX_KEY]
    gid = td[schema.GROUP_ID_KEY]
    # rows of a group are adjacent, share scene and group id; groups differ
    assert torch.equal(idx.view(2, 3), idx.view(2, 3)[:, :1].expand(2, 3))
    assert gid.tolist() == [0, 0, 0, 1, 1, 1]
    # observation values come from the scene: image pixels = i, v_x = i, a_y = 0.5 i, command = i % 4
    i = idx.double()
    assert torch.equal(image.flatten(1).double().mean(-1), i)
    state = td[schema.STATE_KEY].double()
    expected = schema.ego_state_features(torch.stack([i, 0 * i], -1), torch.stack([0 * i, 0.5 * i], -1),
                                         idx % 4)
    assert torch.equal(state, expected.double())
    assert torch.equal(td[schema.COMMAND_KEY], idx % 4)
    texts = td[schema.LANGUAGE_KEY]
    assert list(texts) == [schema.COMMAND_TEXT[schema.Command(int(c))] for c in idx % 4]
    assert not td[PADDING_KEY].any()


def test_check_env_specs_passes():
    env = make_env(seed=0)
    check_env_specs(env)  # raises on any key/shape/dtype/spec mismatch
    check_env_specs(env, break_when_any_done="both")  # and through the auto-reset path


def test_reward_is_the_only_reward_key_and_generic_torchrl_code_reads_it():
    from torchrl.envs import RewardSum, TransformedEnv

    env = make_env(seed=0)
    assert env.reward_key == "reward" and env.reward_keys == ["reward"]
    assert ("reward_terms", NegL2ToExpert.name) in env.observation_spec.keys(include_nested=True)
    assert not env.reset()["reward_terms", NegL2ToExpert.name].any()  # zeros before the step
    summed = TransformedEnv(env, RewardSum())  # a transform that looks the reward up by env.reward_key
    td = summed.rollout(1)
    torch.testing.assert_close(td["next", "episode_reward"], td["next", "reward"])
    terms = td["next", "reward_terms"]
    torch.testing.assert_close(terms[NegL2ToExpert.name], td["next", "reward"].squeeze(-1))
    check_env_specs(summed)


def test_step_rewards_done_and_terms():
    env = make_env(seed=1)
    td = env.reset()
    td = ExpertPolicy(tiny_scenes(5))(td)
    td["action"][0, :, 0] += 2.0  # 2 m off the expert at every pose
    out = env.step(td)
    reward = out["next", "reward"]
    assert reward.shape == (6, 1) and reward.dtype == torch.float32
    assert reward[0].item() == pytest.approx(-2.0)
    assert torch.all(reward[1:] == 0)
    terms = out["next", "reward_terms"]
    assert torch.equal(terms["neg_l2"], reward.squeeze(-1))
    assert not terms["gate_open"].any() and not terms["invalid"].any()
    assert out["next", "done"].all() and out["next", "terminated"].all()
    assert out["next", "done"].shape == (6, 1)
    assert torch.equal(out["next", schema.SCENE_INDEX_KEY], td[schema.SCENE_INDEX_KEY])


@pytest.mark.parametrize("action, match", [
    (torch.zeros(6, 7, 3), r"'action' has shape \(6, 7, 3\), expected \(6, 8, 3\)"),
    (torch.zeros(3, 8, 3), r"expected \(6, 8, 3\)"),
    (torch.zeros(6, 8, 3, dtype=torch.float64), r"dtype torch.float64, expected torch.float32.*\[6, 8, 3\]"),
])
def test_wrong_action_names_the_expected_shape(action, match):
    env = make_env(seed=0)
    td = env.reset()
    if action.shape[0] == 6:
        with pytest.raises(ValueError, match=match):
            env.step(td.set("action", action))
    else:  # a batch of the wrong size cannot even enter the env's TensorDict
        with pytest.raises(ValueError, match=match):
            env._step(TensorDict(action=action))


def test_nan_action_gets_zero_reward_and_invalid_flag():
    env = make_env(seed=0)
    td = env.reset()
    action = torch.zeros(6, 8, 3)
    action[2, 4, 1] = float("nan")
    action[5] = float("inf")
    out = env.step(td.set("action", action))
    reward = out["next", "reward"].squeeze(-1)
    invalid = out["next", "reward_terms", "invalid"]
    assert invalid.tolist() == [False, False, True, False, False, True]
    assert reward[invalid].eq(0).all() and torch.isfinite(reward).all()


def test_seeded_rollouts_are_reproducible():
    def draws(seed):
        env = make_env(seed=seed)
        return torch.stack([env.reset()[schema.SCENE_INDEX_KEY] for _ in range(4)])

    assert torch.equal(draws(3), draws(3))
    assert not torch.equal(draws(3), draws(4))
    env = make_env()
    env.set_seed(3)
    assert torch.equal(torch.stack([env.reset()[schema.SCENE_INDEX_KEY] for _ in range(4)]), draws(3))


def test_rollout_with_constant_velocity_policy():
    env = make_env(seed=0)
    data = env.rollout(3, ConstantVelocityPolicy(), break_when_any_done=False)
    assert data.batch_size == (6, 3)
    assert data["next", "done"].all()
    # constant velocity drives i m/s straight on, the expert i * (k + 1) m: error i * (k + 1) * 0.5 m
    i = data[schema.SCENE_INDEX_KEY].float()
    expected = -(i * 0.5 * torch.arange(1, 9).float().mean())
    torch.testing.assert_close(data["next", "reward"].squeeze(-1), expected)
    # the group id is new at every reset
    assert data[schema.GROUP_ID_KEY][::3].unique().numel() == 2 * 3


def test_sequential_walks_each_scene_once_then_reports_exhaustion():
    env = make_env(num_scenes=2, group_size=2, sampling="sequential")
    seen = []
    while not env.exhausted:
        td = env.reset()
        keep = ~td[PADDING_KEY]
        seen += td[schema.SCENE_INDEX_KEY][keep][::2].tolist()
    assert seen == [0, 1, 2, 3, 4]
    assert td[PADDING_KEY].tolist() == [False, False, True, True]
    with pytest.raises(ScenesExhausted, match="complete"):
        env.reset()
    env.restart_sampling()
    assert env.reset()[schema.SCENE_INDEX_KEY].tolist() == [0, 0, 1, 1]


def test_shards_draw_disjoint_scenes_and_groups():
    envs = [make_env(num_scenes=1, group_size=2, seed=0, shard=(rank, 2)) for rank in range(2)]
    idx = [set(), set()]
    gid = [set(), set()]
    for _ in range(6):
        for r, env in enumerate(envs):
            td = env.reset()
            idx[r] |= set(td[schema.SCENE_INDEX_KEY].tolist())
            gid[r] |= set(td[schema.GROUP_ID_KEY].tolist())
    assert idx == [{0, 2, 4}, {1, 3}]
    assert not gid[0] & gid[1]


def test_step_with_other_scene_index_refetches_the_scenes():
    env = make_env(num_scenes=1, group_size=2, seed=0)
    td = env.reset()
    td[schema.SCENE_INDEX_KEY] = torch.tensor([4, 1])
    td = ExpertPolicy(tiny_scenes(5))(td)
    out = env.step(td)
    assert torch.equal(out["next", "reward"], torch.zeros(2, 1))


def test_scenes_from_a_path_errors_say_where(tmp_path):
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "missing"))):
        SceneReplayEnv(tmp_path / "missing", reward=[NegL2ToExpert()])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty.*index\.json"):
        SceneReplayEnv(str(tmp_path / "empty"), reward=[NegL2ToExpert()])


@pytest.mark.parametrize("kwargs, match", [({"num_scenes": 0}, "num_scenes must be"),
                                           ({"group_size": 1.5}, "group_size must be"),
                                           ({"sampling": "shuffle"}, "sampling must be one of")])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SceneReplayEnv(tiny_scenes(2), reward=[NegL2ToExpert()], **kwargs)

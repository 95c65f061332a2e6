import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs import GymEnv

from envs.factories import NegL2ToExpert, tiny_scenes
from explorevla_rl import schema
from explorevla_rl.envs import GYM_ID, SceneReplayEnv
from explorevla_rl.rewards import RewardModule


def make(**kwargs):
    return gymnasium.make(GYM_ID, scenes=tiny_scenes(4), reward=[NegL2ToExpert()], **kwargs)


def test_check_env_passes():
    env = make()
    check_env(env.unwrapped, skip_render_check=True)  # raises on any API violation


def test_spaces_and_one_step_episode():
    env = make(sampling="sequential")
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert info["scene_index"] == 0 and info["language_instruction"] == "turn left"
    assert obs["image"].shape == (2, 3, 4, 6) and obs["image"].dtype == np.uint8
    obs, reward, terminated, truncated, info = env.step(np.zeros((8, 3), dtype=np.float32))
    assert (terminated, truncated) == (True, False)
    assert reward == 0.0 and info["neg_l2"] == 0.0 and info["invalid"] is False  # scene 0 has expert at 0
    env.reset()
    _, reward, *_ = env.step(np.zeros((8, 3), dtype=np.float32))
    assert reward == pytest.approx(-4.5)  # scene 1: expert x = k + 1, mean distance 4.5 m


def test_bad_action_shape_is_named():
    env = make()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"expected \(8, 3\)"):
        env.step(np.zeros((8, 2), dtype=np.float32))


def test_torchrl_gymenv_gives_the_native_rewards():
    gym_env = GymEnv(GYM_ID, scenes=tiny_scenes(4), reward=[NegL2ToExpert()], sampling="sequential")
    native = SceneReplayEnv(tiny_scenes(4), reward=RewardModule([NegL2ToExpert()]), sampling="sequential")
    gen = torch.Generator().manual_seed(0)
    for _ in range(4):
        action = torch.randn(1, 8, 3, generator=gen)
        td_gym = gym_env.reset()
        td_gym["action"] = action[0]
        r_gym = gym_env.step(td_gym)["next", "reward"]
        td_nat = native.reset()
        assert torch.equal(td_gym["image"], td_nat[schema.IMAGE_KEY][0])
        td_nat["action"] = action
        r_nat = native.step(td_nat)["next", "reward"]
        assert r_gym.item() == pytest.approx(r_nat.item(), rel=1e-6)

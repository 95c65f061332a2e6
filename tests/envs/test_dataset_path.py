"""The env and the gymnasium id over a real (tiny) synthetic dataset directory."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from explorevla_rl import schema
from explorevla_rl.envs import GYM_ID, SceneReplayEnv
from explorevla_rl.envs.baseline_policies import ExpertPolicy
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scenes.synthetic.generate import generate_dataset


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return generate_dataset(tmp_path_factory.mktemp("scenes"), num_scenes=5, seed=3, test_fraction=0.2,
                            image_hw=(8, 14))


def test_env_from_a_path_scores_the_expert_highly(dataset_dir):
    env = SceneReplayEnv(str(dataset_dir), num_scenes=5, sampling="sequential")
    td = env.reset()
    assert td[schema.IMAGE_KEY].shape == (5, 2, 3, 8, 14)
    out = env.step(ExpertPolicy(SceneDataset(dataset_dir))(td))
    assert (out["next", "reward"] > 0.5).all()  # the synthetic expert drives well
    assert not out["next", "reward_terms", "invalid"].any()


def test_split_selects_scenes(dataset_dir):
    train = SceneReplayEnv(dataset_dir, split="train", num_scenes=1, sampling="sequential")
    test = SceneReplayEnv(dataset_dir, split="test", num_scenes=1, sampling="sequential")
    assert len(train.source) + len(test.source) == 5 and len(test.source) >= 1


def test_gymnasium_make_with_a_path(dataset_dir):
    env = gymnasium.make(GYM_ID, scenes=str(dataset_dir))
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    _, reward, terminated, _, info = env.step(np.zeros((8, 3), dtype=np.float32))
    assert terminated and 0.0 <= reward <= 1.0 and "pdms" in info
    obs2, _ = env.reset(seed=1)
    assert np.array_equal(obs["image"], obs2["image"]) and np.array_equal(obs["state"], obs2["state"])

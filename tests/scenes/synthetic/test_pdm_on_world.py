"""The synthetic world against the PDM scorer: the expert drives well, bad driving scores badly."""

import pytest
import torch

from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scenes.synthetic.generate import plan_dataset
from explorevla_rl.scenes.synthetic.world import generate_scene
from explorevla_rl.scoring.scorer import PDMScorer


def _scenes(num: int, seed: int = 2024):
    plans = plan_dataset(num_scenes=num, seed=seed, test_fraction=0.0)
    return stack_scenes([generate_scene(seed=p.seed, road_type=p.road_type, image_hw=(4, 8)) for p in plans])


def _constant_velocity(scenes) -> torch.Tensor:
    t = 0.5 * torch.arange(1, 9, dtype=torch.float64)
    v = scenes.ego_velocity_mps[:, -1, 0]
    poses = torch.zeros(scenes.batch_size[0], 8, 3, dtype=torch.float64)
    poses[..., 0] = v[:, None] * t
    return poses


def _check(scenes, *, min_mean: float) -> None:
    expert = scenes.expert_poses[:, None]  # [B, 1, 8, 3]
    v1 = PDMScorer("v1")(scenes, expert)
    assert not v1["invalid"].any()
    assert v1["score"].mean() >= min_mean
    assert (v1["nc"] == 1).float().mean() >= 0.97 and (v1["dac"] == 1).float().mean() >= 0.97
    # constant velocity along the current heading is worse than the expert where the road turns or stops
    turning = torch.tensor([t in ("curve", "intersection") for t in scenes.scene_type])
    cv = PDMScorer("v1")(scenes, _constant_velocity(scenes)[:, None])
    assert cv["score"][turning].mean() < v1["score"][turning].mean() - 0.05
    # 40 m to the left within 4 s leaves every road of the world
    off = scenes.expert_poses.clone()
    off[..., 1] += torch.linspace(5.0, 40.0, 8, dtype=torch.float64)
    off_road = PDMScorer("v1")(scenes, off[:, None])
    assert (off_road["dac"] == 0).all() and (off_road["score"] == 0).all()


def test_expert_scores_well_on_24_scenes():
    _check(_scenes(24), min_mean=0.95)


@pytest.mark.slow
def test_expert_scores_a_mean_pdms_of_at_least_095_over_200_scenes():
    _check(_scenes(200, seed=7), min_mean=0.95)

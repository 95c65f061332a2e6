"""The synthetic world against the PDM scorer: the expert drives well, bad driving scores badly."""

import pytest
import shapely
import torch
from shapely.geometry import Polygon

from explorevla_rl import schema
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
    # a swerve off the road
    off, chosen = _off_road(scenes)
    assert chosen.float().mean() >= 0.5
    off_road = PDMScorer("v1")(scenes, off[:, None])
    assert (off_road["dac"][chosen] == 0).all() and (off_road["score"][chosen] == 0).all()


def _off_road(scenes) -> tuple[torch.Tensor, torch.Tensor]:
    """Per scene, the expert shifted sideways (ramping up over the first 2 s) by the smallest of 8, 12, 16
    or 20 m, left or right, that puts its last poses off the drivable area (and that a tracker can follow:
    at most 0.6 x the distance the expert covers in 2 s)."""
    ramp = torch.clamp(torch.arange(1, 9, dtype=torch.float64) / 4.0, max=1.0)
    out = scenes.expert_poses.clone()
    chosen = torch.zeros(scenes.batch_size[0], dtype=torch.bool)
    for b in range(scenes.batch_size[0]):
        drivable = shapely.union_all([
            Polygon(scenes.polygon_xy[b, q, : int(scenes.polygon_num_vertices[b, q])].numpy())
            for q in range(scenes.polygon_xy.shape[1])
            if int(scenes.polygon_layer[b, q]) in [int(m) for m in schema.DRIVABLE_LAYERS]])
        ego = scenes.ego_pose[b, -1]
        c, s = torch.cos(ego[2]), torch.sin(ego[2])
        for offset in (8.0, 12.0, 16.0, 20.0):
            if offset > 0.6 * float(scenes.expert_poses[b, 3, 0]):
                break  # a slow ego cannot swerve that far (its tracker would not follow)
            for side in (1.0, -1.0):
                cand = scenes.expert_poses[b].clone()
                cand[:, 1] += side * offset * ramp
                gx = ego[0] + c * cand[4:, 0] - s * cand[4:, 1]
                gy = ego[1] + s * cand[4:, 0] + c * cand[4:, 1]
                if not shapely.intersects_xy(drivable.buffer(3.0), gx.numpy(), gy.numpy()).any():
                    out[b], chosen[b] = cand, True
                    break
            if chosen[b]:
                break
    return out, chosen


def test_expert_scores_well_on_24_scenes():
    _check(_scenes(24), min_mean=0.95)


@pytest.mark.slow
def test_expert_scores_a_mean_pdms_of_at_least_095_over_200_scenes():
    _check(_scenes(200, seed=7), min_mean=0.95)

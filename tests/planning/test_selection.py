"""Scoring for selection: progress normalised over all proposals of a scene; ties to the lowest index."""

import pytest
import torch

from explorevla_rl.planning.observation import build_observation, scoring_scene
from explorevla_rl.planning.selection import score_proposals, select_best
from explorevla_rl.scenes.scene import stack_scenes
from tests.planning.factories import straight_road

F64 = torch.float64


def test_select_best_takes_the_first_of_equal_scores():
    g = torch.Generator().manual_seed(0)
    scores = torch.randint(0, 3, (200, 15), generator=g).to(F64) / 2.0
    expected = [row.tolist().index(max(row.tolist())) for row in scores]
    assert select_best(scores).tolist() == expected


def _straight_proposals(speeds_mps):
    t = torch.arange(41, dtype=F64) * 0.1
    rows = [torch.stack([v * t, torch.zeros_like(t), torch.zeros_like(t)], -1) for v in speeds_mps]
    return torch.stack(rows)[None]  # [1, N, 41, 3]


def _obs_scenes(**kw):
    scenes = stack_scenes([straight_road(**kw)])
    return scoring_scene(scenes, build_observation(scenes))


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_progress_is_normalised_by_the_best_of_the_group(version):
    out = score_proposals(_obs_scenes(), _straight_proposals([2.0, 5.0, 8.0]), version=version)
    raw = out["progress_raw"][0]
    assert (raw[1:] > raw[:-1]).all() and raw.max() > 5.0
    assert out["ep"][0].tolist() == pytest.approx((raw / raw.max()).tolist(), abs=1e-12)
    assert out["nc"][0].tolist() == [1.0] * 3 and out["dac"][0].tolist() == [1.0] * 3
    if version == "v1":
        expected = (5.0 * out["ep"] + 5.0 * out["ttc"] + 2.0 * out["comfort"]) / 12.0
    else:
        expected = (5.0 * out["ep"] + 5.0 * out["ttc"] + 2.0 * out["lk"] + 2.0) / 14.0
        assert out["hc"][0].tolist() == [1.0] * 3
    assert out["score"][0].tolist() == pytest.approx(expected[0].tolist(), abs=1e-12)


def test_short_progress_everywhere_gives_full_ep():
    scene_kw = dict(speed_mps=0.0)
    out = score_proposals(_obs_scenes(**scene_kw), _straight_proposals([0.0, 0.5, 1.0]), version="v1")
    assert out["progress_raw"].max() < 5.0
    assert out["ep"][0].tolist() == [1.0, 1.0, 1.0]


def test_a_collision_zeroes_the_score_and_its_masked_progress():
    # a stopped vehicle 20 m ahead: the 8 m/s proposal drives into it within 4 s
    out = score_proposals(
        _obs_scenes(objects=[dict(x=20.0, y=0.0)]), _straight_proposals([2.0, 8.0]), version="v1"
    )
    assert out["nc"][0].tolist() == [1.0, 0.0]
    assert out["score"][0, 1].item() == 0.0 and out["ep"][0, 1].item() == 0.0
    assert out["ep"][0, 0].item() == 1.0  # the only non-colliding proposal sets the maximum


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_sub_scores_equal_the_public_scorer_when_the_proposal_starts_at_the_ego(version):
    """For proposals whose t0 pose is the ego pose, the composed selection scorer and `PDMScorer` agree."""
    from explorevla_rl.planning.pdm_closed import _to_local
    from explorevla_rl.scoring import PDMScorer

    scenes = stack_scenes(
        [
            straight_road(
                objects=[dict(x=20.0, y=0.0, speed=1.0), dict(x=35.0, y=3.0)], red_light_x_m=(40.0, 50.0)
            )
        ]
    )
    obs_scenes = scoring_scene(scenes, build_observation(scenes))
    proposals = _straight_proposals([2.0, 5.0, 8.0, 12.0])  # from the ego pose (the origin), heading 0
    mine = score_proposals(obs_scenes, proposals, version=version)
    rel = _to_local(proposals, scenes.ego_pose[:, -1])[:, :, 1:]  # [1, 4, 40, 3] at t = 0.1 .. 4.0 s
    theirs = PDMScorer(version, return_internals=True)(obs_scenes, rel, interval_s=0.1)
    keys = ["nc", "dac", "ttc", "ddc"] + (["comfort"] if version == "v1" else ["tlc", "lk"])
    for key in keys:
        assert mine[key][0].tolist() == theirs[key][0].tolist(), key
    assert mine["progress_raw"][0].tolist() == pytest.approx(theirs["progress_raw"][0].tolist(), abs=1e-9)
    assert mine["nc"][0].tolist() != [1.0] * 4  # the fast proposals hit the slow vehicle
    if version == "v2":
        assert mine["tlc"][0].tolist() != [1.0] * 4  # and the fastest enters the red connector

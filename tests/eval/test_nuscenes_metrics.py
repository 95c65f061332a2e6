"""nuScenes planning metrics against values computed by hand on a two-sample example."""

import math

import pytest
import torch

from explorevla_rl.eval.nuscenes_metrics import (
    box_corners,
    boxes_overlap,
    ego_collisions,
    l2_per_step,
    planning_metrics,
    reduce_horizons,
    table8,
)

FAR = [100.0, 100.0, 0.0, 1.0, 1.0]


def _example():
    """Ego box 4.084 x 1.85 m (half 2.042 x 0.925), axis-aligned, centre 0.5 m ahead of the waypoint
    (x from -1.542 to +2.542 around it); agents (x, y, yaw, length, width).

    Sample 0: gt (2k, 0), pred y offsets 0, .5, 1, 1, 2, 3  -> errors 0, .5, 1, 1, 2, 3.
      step 2: agent (6, 2.5) 4 x 2 m: pred (6, 1) reaches y 1.925 > 1.5 -> hit; gt (6, 0) does not.
      step 5: agent (12, 1.5) 4 x 2 m: gt (12, 0) reaches y 0.925 > 0.5 -> gt hits, so the step is excluded.
    Sample 1: gt (2k, 0), pred x + 1 for steps 0-4, (15, 4) at step 5 -> errors 1, 1, 1, 1, 1, 5.
      step 0: agent (5.5, 0) 1 x 1 m: pred (3, 0) reaches x 5.542 > 5 -> hit; gt reaches 4.542.
      step 3: agent (11.5, 2.5) yaw 90 deg, 4 m long (along y), 1 m wide: x in [11, 12], y in [0.5, 4.5];
              pred (9, 0) reaches x 11.542 -> hit; gt (8, 0) reaches 10.542; unrotated it would miss.
      step 5: an invalid agent on top of pred (15, 4): ignored.
    """
    k = torch.arange(1, 7, dtype=torch.float64) * 2.0
    gt = torch.stack([k, torch.zeros(6, dtype=torch.float64)], -1).expand(2, 6, 2).clone()
    pred = gt.clone()
    pred[0, :, 1] = torch.tensor([0.0, 0.5, 1.0, 1.0, 2.0, 3.0])
    pred[1, :5, 0] += 1.0
    pred[1, 5] = torch.tensor([15.0, 4.0])
    agents = torch.tensor(FAR, dtype=torch.float64).expand(2, 6, 1, 5).clone()
    agents[0, 2, 0] = torch.tensor([6.0, 2.5, 0.0, 4.0, 2.0])
    agents[0, 5, 0] = torch.tensor([12.0, 1.5, 0.0, 4.0, 2.0])
    agents[1, 0, 0] = torch.tensor([5.5, 0.0, 0.0, 1.0, 1.0])
    agents[1, 3, 0] = torch.tensor([11.5, 2.5, math.pi / 2, 4.0, 1.0])
    agents[1, 5, 0] = torch.tensor([15.0, 4.0, 0.0, 4.0, 2.0])
    valid = torch.ones(2, 6, 1, dtype=torch.bool)
    valid[1, 5, 0] = False
    return pred, gt, agents, valid


def test_l2_per_step_and_invalid_steps():
    pred, gt, _, _ = _example()
    l2 = l2_per_step(pred, gt)
    assert l2.tolist() == [[0.0, 0.5, 1.0, 1.0, 2.0, 3.0], [1.0, 1.0, 1.0, 1.0, 1.0, 5.0]]
    valid = torch.ones(2, 6, dtype=torch.bool)
    valid[1, 5] = False
    assert l2_per_step(pred, gt, valid)[1, 5] == 0.0


def test_collisions_per_step():
    pred, gt, agents, valid = _example()
    assert ego_collisions(pred, agents, valid).tolist() == [
        [False, False, True, False, False, True],
        [True, False, False, True, False, False],
    ]
    assert ego_collisions(gt, agents, valid).tolist() == [[False] * 5 + [True], [False] * 6]
    unrotated = agents.clone()
    unrotated[1, 3, 0, 2] = 0.0
    assert not ego_collisions(pred, unrotated, valid)[1, 3]
    assert ego_collisions(pred, agents)[1, 5]  # the invalid agent counts when no mask is given


def test_both_protocols_hand_computed():
    pred, gt, agents, valid = _example()
    m = planning_metrics(pred, gt, agents, valid)
    assert m["per_step"]["l2"] == pytest.approx([0.5, 0.75, 1.0, 1.0, 1.5, 4.0])
    assert m["per_step"]["collision"] == pytest.approx([0.5, 0.0, 0.5, 0.5, 0.0, 0.0])  # step 5 excluded
    uniad, stp3 = m["uniad"], m["stp3"]
    assert (uniad["l2_1s"], uniad["l2_2s"], uniad["l2_3s"]) == pytest.approx((0.75, 1.0, 4.0))
    assert uniad["l2_avg"] == pytest.approx(5.75 / 3)
    assert (stp3["l2_1s"], stp3["l2_2s"], stp3["l2_3s"]) == pytest.approx((0.625, 0.8125, 8.75 / 6))
    assert stp3["l2_avg"] == pytest.approx((0.625 + 0.8125 + 8.75 / 6) / 3)
    assert (uniad["collision_1s"], uniad["collision_2s"], uniad["collision_3s"]) == pytest.approx((0, 0.5, 0))
    assert uniad["collision_avg"] == pytest.approx(1 / 6)
    assert (stp3["collision_1s"], stp3["collision_2s"], stp3["collision_3s"]) == pytest.approx(
        (0.25, 0.375, 0.25)
    )
    assert stp3["collision_avg"] == pytest.approx(0.875 / 3)
    assert stp3["num_samples"] == uniad["num_samples"] == 2


def test_invalid_ground_truth_steps_count_zero_but_stay_in_the_total():
    pred, gt, agents, valid = _example()
    gt_valid = torch.ones(2, 6, dtype=torch.bool)
    gt_valid[1, 5] = False
    m = planning_metrics(pred, gt, agents, valid, gt_valid=gt_valid)
    assert m["uniad"]["l2_3s"] == pytest.approx((3.0 + 0.0) / 2)


def test_separating_axes_beat_the_bounding_box():
    one = torch.tensor(1.0, dtype=torch.float64)
    square = box_corners(torch.zeros(2, dtype=torch.float64), 0 * one, 2 * one, 2 * one)
    # a 45-degree diamond whose bounding box overlaps [-1, 1]^2 but whose edge x + y = 3.186 stays outside
    diamond = box_corners(torch.tensor([2.3, 2.3], dtype=torch.float64), one * math.pi / 4, 2 * one, 2 * one)
    assert diamond[..., 0].min() < 1.0 and diamond[..., 1].min() < 1.0
    assert not boxes_overlap(square, diamond)
    assert boxes_overlap(square, diamond - 0.7)  # nearest edge x + y = 3.186 - 1.4 < 2
    assert not boxes_overlap(square, square + torch.tensor([2.0, 0.0], dtype=torch.float64))  # touching


def test_box_centre_offset():
    traj = torch.zeros(1, 1, 2)
    ahead = torch.tensor([[[[3.0, 0.0, 0.0, 1.0, 1.0]]]])  # x in [2.5, 3.5]
    behind = torch.tensor([[[[-2.5, 0.0, 0.0, 1.0, 1.0]]]])  # x in [-3, -2]
    assert ego_collisions(traj, ahead)[0, 0] and not ego_collisions(traj, behind)[0, 0]  # [-1.542, 2.542]
    centred = dict(ego_center_offset_m=0.0)  # [-2.042, 2.042]
    assert not ego_collisions(traj, ahead, **centred)[0, 0] and ego_collisions(traj, behind, **centred)[0, 0]


def test_heading_option_rotates_the_ego_box():
    traj = torch.tensor([[[0.0, 0.0, math.pi / 2]]])
    agents = torch.tensor([[[[0.0, 1.8, 0.0, 1.0, 1.0]]]])  # y in [1.3, 2.3]
    assert not ego_collisions(traj, agents)[0, 0]
    assert ego_collisions(traj, agents, use_heading=True)[0, 0]  # 4.084 m along y, 0.5 m ahead: up to 2.542
    with pytest.raises(ValueError, match="use_heading=True needs"):
        ego_collisions(traj[..., :2], agents, use_heading=True)


def test_table8_rows_and_markdown():
    pred, gt, agents, valid = _example()
    rows, md = table8({"ExploreVLA": planning_metrics(pred, gt, agents, valid)})
    assert set(rows) == {"ExploreVLA (stp3)", "ExploreVLA (uniad)"}
    assert rows["ExploreVLA (uniad)"]["l2_3s_m"] == pytest.approx(4.0)
    assert rows["ExploreVLA (uniad)"]["collision_2s_pct"] == pytest.approx(50.0)
    lines = md.splitlines()
    assert lines[0].startswith("| Method | Protocol | L2 1s |") and len(lines) == 4
    assert lines[2] == "| ExploreVLA | ST-P3 | 0.62 | 0.81 | 1.46 | 0.97 | 25.00 | 37.50 | 25.00 | 29.17 |"
    with pytest.raises(ValueError, match="lacks"):
        table8({"x": {"stp3": {"l2_1s": 0.1}}})


def test_bad_inputs_raise_clear_errors():
    pred, gt, agents, valid = _example()
    with pytest.raises(ValueError, match="agents has shape"):
        planning_metrics(pred, gt, agents[:, :5], valid[:, :5])
    with pytest.raises(ValueError, match="B and T must agree"):
        l2_per_step(pred, gt[:, :4])
    with pytest.raises(ValueError, match="protocol must be one of"):
        reduce_horizons(torch.zeros(6), protocol="vad")
    with pytest.raises(ValueError, match="not a waypoint time"):
        reduce_horizons(torch.zeros(6), protocol="stp3", horizons_s=(4.0,))


def _scene():
    from explorevla_rl import schema
    from explorevla_rl.scenes.scene import Scene, stack_scenes

    scene = Scene.blank(num_agents=2, token="n")
    scene.ego_pose[-1] = torch.tensor([10.0, 5.0, math.pi / 2], dtype=torch.float64)  # heading north
    scene.expert_poses[:, 0] = torch.arange(1, 9, dtype=torch.float64) * 2.0
    scene.has_expert = torch.tensor(True)
    for a, cls in enumerate((schema.AgentClass.VEHICLE, schema.AgentClass.TRAFFIC_CONE)):
        scene.agent_class[a] = int(cls)
        scene.agent_valid[a] = True
        scene.agent_size_m[a] = torch.tensor([4.0, 2.0, 1.5], dtype=torch.float64)
        scene.agent_present[a, 10] = True  # 1.0 s: frame 10 at 10 Hz
        # global (7, 9) heading north = ego frame (4 forward, 3 left), yaw 0
        scene.agent_pose[a, 10] = torch.tensor([7.0, 9.0, math.pi / 2], dtype=torch.float64)
    return stack_scenes([scene])


def test_scene_inputs_are_in_the_ego_frame():
    from explorevla_rl.eval.nuscenes_metrics import scene_planning_inputs

    inputs = scene_planning_inputs(_scene())
    assert inputs["gt"].shape == (1, 6, 3) and inputs["gt_valid"].all()
    torch.testing.assert_close(
        inputs["agents"][0, 1, 0], torch.tensor([4.0, 3.0, 0.0, 4.0, 2.0], dtype=torch.float64)
    )
    # only the vehicle, only at 1.0 s (the cone is not an agent class)
    assert inputs["agents_valid"][0].tolist() == [[False, False], [True, False]] + [[False, False]] * 4


def test_scene_planning_metrics():
    from explorevla_rl.eval.nuscenes_metrics import scene_planning_metrics

    scenes = _scene()
    pred = scenes.expert_poses.clone()
    pred[0, 1, 1] = 2.0  # 2 m left at 1.0 s: ego y in [1.075, 2.925] meets the vehicle's [2, 4]
    m = scene_planning_metrics(pred, scenes)
    assert m["per_step"]["collision"] == [0.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    assert m["per_step"]["l2"] == pytest.approx([0.0, 2.0, 0.0, 0.0, 0.0, 0.0])
    assert m["uniad"]["collision_1s"] == 1.0 and m["stp3"]["collision_1s"] == 0.5
    with pytest.raises(ValueError, match="pred has shape"):
        scene_planning_metrics(pred[:, :4], scenes)

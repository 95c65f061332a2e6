"""nuScenes open-loop evaluation on scenes converted from the hand-made release, checked by hand."""

import argparse
import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from explorevla_rl.convert.nuscenes import convert_nuscenes
from explorevla_rl.eval.nuscenes_metrics import (
    REAR_AXLE_EGO_CENTER_OFFSET_M,
    UNIAD_EGO_LENGTH_M,
    evaluate_planning,
    metrics_from_sums,
    planning_metrics,
    planning_step_sums,
)
from tests.convert import fixtures_nuscenes as fx


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    release = fx.write_nuscenes_fixture(tmp_path_factory.mktemp("nuscenes"))
    out = tmp_path_factory.mktemp("converted")
    convert_nuscenes(release, version=fx.VERSION, out_dir=out, image_hw=None)  # the files' 16 x 32
    return out


def _fast_policy(td):
    """8 m per 0.5 s straight ahead (16 m/s) in every scene."""
    steps = torch.arange(1, 9, dtype=torch.float32) * 8.0
    traj = torch.stack([steps, torch.zeros(8), torch.zeros(8)], -1)  # [8, 3]
    return td.set("action", traj.expand(td.shape[0], 8, 3).clone())


def test_l2_and_collisions_by_hand_on_scene_a(converted):
    """Scene A, windows at t0 = 1.5 s and 2.0 s; the car drives ahead in the ego lane (yaw 0, y 0).

    Expert x_n = s(t0 + n/2) - s(t0), s(t) = 5 t + t^2 / 2; the car's centre x_n = 20 + 4 t0 + 2 n - s(t0).
    Ego box x in [x - 0.602, x + 3.482] (4.084 m, centre 1.44 m ahead), car x in [xc - 2.25, xc + 2.25].
      t0 = 1.5: expert 3.375, 7, 10.875, 15, 19.375, 24; car 19.375 + 2 (n - 1)
                prediction 8 n hits at n = 2, 3; the expert itself hits at n = 6 (24 + 3.482 > 27.125)
      t0 = 2.0: expert 3.625, 7.5, 11.625, 16, 20.625, 25.5; car 18 + 2 (n - 1)
                prediction hits at n = 2, 3; the expert hits at n = 5, 6
    """
    m = evaluate_planning(_fast_policy, converted, split="train")
    assert m["num_scenes"] == 2
    l2 = [(4.625 + 4.375) / 2, (9.0 + 8.5) / 2, (13.125 + 12.375) / 2, (17 + 16) / 2, (20.625 + 19.375) / 2,
          (24 + 22.5) / 2]
    assert m["per_step"]["l2"] == pytest.approx(l2)
    assert m["per_step"]["collision"] == [0.0, 1.0, 1.0, 0.0, 0.0, 0.0]
    uniad_l2 = (m["uniad"]["l2_1s"], m["uniad"]["l2_2s"], m["uniad"]["l2_3s"])
    assert uniad_l2 == pytest.approx((8.75, 16.5, 23.25))
    assert m["stp3"]["l2_1s"] == pytest.approx((4.5 + 8.75) / 2)
    assert m["stp3"]["l2_3s"] == pytest.approx(sum(l2) / 6)
    assert (m["uniad"]["collision_1s"], m["uniad"]["collision_2s"]) == (1.0, 0.0)
    assert (m["stp3"]["collision_1s"], m["stp3"]["collision_2s"], m["stp3"]["collision_3s"]) == pytest.approx(
        (0.5, 0.5, 1 / 3))
    # a box centred on the waypoint spans [x - 2.042, x + 2.042]: at n = 2 its front 18.042 misses the car's
    # rear 19.125 at t0 = 1.5 but meets 17.75 at t0 = 2.0; n = 3 still hits in both
    centred = evaluate_planning(_fast_policy, converted, split="train", ego_center_offset_m=0.0)
    assert centred["per_step"]["collision"] == [0.0, 0.5, 1.0, 0.0, 0.0, 0.0]
    # the scene-level function defaults to the rear-axle offset too; the protocol-level one to UniAD's 0.5 m
    from explorevla_rl.eval.nuscenes_metrics import scene_planning_metrics
    from explorevla_rl.scenes.dataset import SceneDataset

    scenes = SceneDataset(converted, split="train").batch([0, 1])
    pred = _fast_policy(TensorDict(batch_size=[2]))["action"]
    assert scene_planning_metrics(pred, scenes)["per_step"] == m["per_step"]
    half_metre = scene_planning_metrics(pred, scenes, ego_center_offset_m=0.5)["per_step"]["collision"]
    assert half_metre == [0.0, 0.5, 1.0, 0.0, 0.0, 0.0]  # n = 2: front 16 + 2.542 meets 17.75, not 19.125
    assert pytest.approx(1.44) == REAR_AXLE_EGO_CENTER_OFFSET_M and UNIAD_EGO_LENGTH_M == 4.084


def test_l2_by_hand_on_the_left_turn(converted):
    """Scene B: 20 m circle, 0.15 rad per keyframe; the straight prediction is off by |(8 n, 0) - arc|."""
    m = evaluate_planning(_fast_policy, converted, split="val")
    phi = 0.15 * np.arange(1, 7)
    expert = np.stack([20 * np.sin(phi), 20 * (1 - np.cos(phi))], -1)
    want = np.linalg.norm(np.stack([8.0 * np.arange(1, 7), np.zeros(6)], -1) - expert, axis=-1)
    assert m["per_step"]["l2"] == pytest.approx(want.tolist())
    assert m["per_step"]["collision"] == [0.0] * 6  # the bus is parked 6 m to the right, behind the turn
    assert m["num_scenes"] == 1


def test_constant_velocity_lags_the_accelerating_expert(converted):
    """Scene A accelerates at 1 m/s^2; the state's speed is the backward difference, 0.25 m/s below the true
    speed at t0, so after n steps the plan is 0.25 * 0.5 n + 0.5 * (0.5 n)^2 = 0.125 n (n + 1) m short."""
    from explorevla_rl.envs.baseline_policies import ConstantVelocityPolicy

    m = evaluate_planning(ConstantVelocityPolicy(), converted, split="train", batch_size=1)
    assert m["per_step"]["l2"] == pytest.approx([0.125 * n * (n + 1) for n in range(1, 7)])
    assert m["per_step"]["collision"] == [0.0] * 6 and m["num_scenes"] == 2
    # scene B: the backward difference over 0.15 rad of a 20 m circle is the chord, 40 sin(0.075) m / 0.5 s
    m = evaluate_planning(ConstantVelocityPolicy(), converted, split="val")
    n = np.arange(1, 7)
    step_m = 40 * math.sin(0.075)
    want = np.hypot(step_m * n - 20 * np.sin(0.15 * n), 20 * (1 - np.cos(0.15 * n)))
    assert m["per_step"]["l2"] == pytest.approx(want.tolist(), rel=1e-6)


def test_batches_add_up_to_the_whole():
    g = torch.Generator().manual_seed(0)
    pred, gt = torch.randn(5, 6, 2, generator=g) * 3, torch.randn(5, 6, 2, generator=g) * 3
    agents = torch.cat([torch.randn(5, 6, 3, 2, generator=g) * 3, torch.zeros(5, 6, 3, 1),
                        torch.full((5, 6, 3, 2), 2.0)], -1)
    whole = planning_metrics(pred, gt, agents)
    a, b = planning_step_sums(pred[:2], gt[:2], agents[:2]), planning_step_sums(pred[2:], gt[2:], agents[2:])
    parts = metrics_from_sums({k: a[k] + b[k] for k in a})
    for protocol in ("stp3", "uniad"):
        for key, value in whole[protocol].items():
            assert parts[protocol][key] == pytest.approx(value)
    with pytest.raises(ValueError, match="at least one sample"):
        metrics_from_sums({"l2": torch.zeros(6), "collision": torch.zeros(6), "count": torch.tensor(0)})


def test_eval_command_nuscenes_metric(converted, tmp_path, capsys):
    from explorevla_rl.eval.commands import register
    from explorevla_rl.eval.evaluate import as_policy, plan_trajectories
    from explorevla_rl.scenes.dataset import SceneDataset
    from explorevla_rl.training.builders import load_policy_model
    from explorevla_rl.world_model.checkpoint import save_checkpoint
    from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    from explorevla_rl.world_model.model import UnifiedModel

    torch.manual_seed(0)
    config = ModelConfig(tokenizer=TokenizerConfig(image_hw=fx.IMAGE_HW, downsample=8, codebook_size=16,
                                                   base_channels=8, max_channels=16),
                         dim=32, num_layers=2, num_heads=4)
    checkpoint = save_checkpoint(tmp_path / "stage1", UnifiedModel(config).eval())
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    base = ["eval", "--scenes", str(converted), "--checkpoint", str(checkpoint), "--metric", "nuscenes",
            "--device", "cpu"]
    args = parser.parse_args([*base, "--split", "val", "--out", str(tmp_path / "out")])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "val split, 1 scenes, nuScenes open-loop planning" in printed
    assert "| Method | Protocol | L2 1s |" in printed and "| stage1 | UniAD |" in printed
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    # the same numbers by hand from the model's own plan: L2 at 3 s is the 6th waypoint's error
    scenes = SceneDataset(converted, split="val").batch([0])
    plan = plan_trajectories(as_policy(load_policy_model(checkpoint, device="cpu")), scenes)[0]  # [8, 3]
    err = torch.linalg.vector_norm(plan[5, :2].double() - scenes.expert_poses[0, 5, :2]).item()
    assert metrics["uniad"]["l2_3s"] == pytest.approx(err, rel=1e-5)
    assert math.isfinite(metrics["stp3"]["l2_avg"]) and metrics["metric"] == "nuscenes"
    assert (tmp_path / "out" / "table.md").read_text().startswith("| Method | Protocol |")

    args = parser.parse_args(base)  # default split "test": a converted nuScenes dataset has none
    assert args.func(args) == 1
    assert "pass --split val" in capsys.readouterr().err
    args = parser.parse_args([*base, "--split", "val", "--best-of-n"])
    assert args.func(args) == 2
    assert "does not apply to --metric nuscenes" in capsys.readouterr().err

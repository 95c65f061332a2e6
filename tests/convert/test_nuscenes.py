"""The nuScenes converter on the hand-made release of `fixtures_nuscenes`, values checked by hand."""

import argparse
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from explorevla_rl import schema
from explorevla_rl.convert.nuscenes import (
    ConversionError,
    agent_class_of,
    backward_kinematics,
    convert_nuscenes,
    driving_command,
    interpolate_keyframes,
    scene_type_of,
    to_local_frame,
)
from explorevla_rl.scenes.dataset import SceneDataset
from tests.convert import fixtures_nuscenes as fx


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return fx.write_nuscenes_fixture(tmp_path_factory.mktemp("nuscenes"))


@pytest.fixture(scope="module")
def dataset(release, tmp_path_factory):
    out = tmp_path_factory.mktemp("converted")
    summary = convert_nuscenes(release, version=fx.VERSION, out_dir=out, image_hw=None)  # the files' 16 x 32
    assert summary.scenes_per_split == {"train": 2, "val": 1}
    assert summary.num_nuscenes_scenes == 2
    return SceneDataset(out)


def _scene(dataset, token):
    return dataset[token]


# ------------------------------------------------------------------------------------------------
# pure helpers
def test_driving_command_thresholds():
    assert driving_command(lateral_right_m=2.0) is schema.Command.RIGHT
    assert driving_command(lateral_right_m=-2.0) is schema.Command.LEFT
    assert driving_command(lateral_right_m=1.99) is schema.Command.STRAIGHT
    assert driving_command(lateral_right_m=-1.99) is schema.Command.STRAIGHT


def test_backward_kinematics_rotates_into_body_frame():
    # heading 90 deg, moving north 1, 2, 3 m per 0.5 s step: body-frame x is forward
    poses = np.array([[0.0, 0.0, math.pi / 2], [0.0, 1.0, math.pi / 2], [0.0, 3.0, math.pi / 2],
                      [0.0, 6.0, math.pi / 2]])
    v, a = backward_kinematics(poses, step_s=0.5)
    np.testing.assert_allclose(v, [[2.0, 0.0], [2.0, 0.0], [4.0, 0.0], [6.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(a, [[4.0, 0.0]] * 4, atol=1e-12)
    with pytest.raises(ValueError, match="at least 3 poses"):
        backward_kinematics(poses[:2], step_s=0.5)


def test_to_local_frame_wraps_heading():
    origin = np.array([1.0, 1.0, math.pi / 2])  # (-pi + 0.1) - pi / 2 wraps to pi / 2 + 0.1
    out = to_local_frame(np.array([[1.0, 3.0, -math.pi + 0.1], [0.0, 1.0, math.pi / 2]]), origin)
    np.testing.assert_allclose(out, [[2.0, 0.0, math.pi / 2 + 0.1], [0.0, 1.0, 0.0]],
                               atol=1e-12)


def test_interpolate_keyframes_gaps_and_angles():
    values = np.full((11, 2), np.nan)
    annotated = np.zeros(11, dtype=bool)
    values[[1, 2, 4]] = [[0.0, 3.0], [1.0, -3.0], [5.0, 0.0]]
    annotated[[1, 2, 4]] = True
    out, present = interpolate_keyframes(values, annotated, angle_columns=(1,))
    assert np.flatnonzero(present).tolist() == [5, 6, 7, 8, 9, 10, 20]  # keyframe 3 missing: no 11..19
    assert out[7, 0] == pytest.approx(0.4)
    assert out[7, 1] == pytest.approx(3.0 + 0.4 * (2 * math.pi - 6.0))  # the short way across pi
    assert out[20, 0] == 5.0 and out[11, 0] == 0.0


def test_categories_and_scene_types():
    assert agent_class_of("vehicle.motorcycle") is schema.AgentClass.BICYCLE
    assert agent_class_of("vehicle.bus.bendy") is schema.AgentClass.VEHICLE
    assert agent_class_of("human.pedestrian.child") is schema.AgentClass.PEDESTRIAN
    assert agent_class_of("movable_object.barrier") is schema.AgentClass.BARRIER
    assert agent_class_of("animal") is schema.AgentClass.GENERIC_OBJECT
    assert scene_type_of("Night, rain, peds") == "night-rain"
    assert scene_type_of("Parked cars") == "day"


# ------------------------------------------------------------------------------------------------
# converted scenes
def test_tokens_splits_and_identity(dataset):
    assert dataset.tokens == ["asample03", "asample04", "bsample03"]
    assert dataset.splits == ["train", "train", "val"]
    a, b = dataset["asample03"], dataset["bsample03"]
    assert (a.log_name, a.source, a.scene_type, b.log_name, b.scene_type) == (
        "scene-0061", "nuscenes", "day", "scene-0103", "night")
    assert int(a.timestamp_us) == fx.START_US[fx.SCENE_A] + 3 * fx.STEP_US
    assert a.ego_time_us.tolist() == [fx.START_US[fx.SCENE_A] + i * fx.STEP_US for i in range(4)]
    assert a.polygon_xy.shape[0] == 0 and a.centerline.shape[0] == 0 and a.reference_poses.shape[0] == 0


def test_ego_history_kinematics_and_expert(dataset):
    a = dataset["asample03"]
    np.testing.assert_allclose(a.ego_pose.numpy(), [fx.ego_pose(fx.SCENE_A, i) for i in range(4)], atol=1e-9)
    # s(t) = 5 t + t^2 / 2 at 0, .5, 1, 1.5 s: 0, 2.625, 5.5, 8.625 m -> backward differences / 0.5 s
    np.testing.assert_allclose(a.ego_velocity_mps.numpy(), [[5.25, 0], [5.25, 0], [5.75, 0], [6.25, 0]],
                               atol=1e-9)
    np.testing.assert_allclose(a.ego_acceleration_mps2.numpy(), [[1.0, 0.0]] * 4, atol=1e-9)
    expert_x = [fx.ego_s_m(1.5 + 0.5 * k) - 8.625 for k in range(1, 9)]  # 3.375, 7.0, ...
    assert expert_x[:2] == [3.375, 7.0]
    np.testing.assert_allclose(a.expert_poses.numpy(), np.stack([expert_x, [0] * 8, [0] * 8], -1), atol=1e-9)
    assert bool(a.has_expert)
    b = dataset["bsample03"]  # circle of 20 m at 0.3 rad/s: 0.15 rad per keyframe
    dphi = 0.15 * np.arange(1, 9)
    np.testing.assert_allclose(b.expert_poses.numpy(),
                               np.stack([20 * np.sin(dphi), 20 * (1 - np.cos(dphi)), dphi], -1), atol=1e-9)


def test_command_follows_the_lidar_three_seconds_ahead(dataset):
    a, b = dataset["asample03"], dataset["bsample03"]
    assert (int(a.command), a.command_text) == (int(schema.Command.STRAIGHT), "go straight")
    # scene B: ego 0.9 rad further round the circle; lidar 0.94 m ahead of the rear axle, x to the right
    ego_y = 20 * (1 - math.cos(0.9)) + 0.94 * math.sin(0.9)  # left of the t0 rear axle
    assert -ego_y == pytest.approx(-8.304, abs=1e-3)
    assert (int(b.command), b.command_text) == (int(schema.Command.LEFT), "turn left")


def test_camera_frames_and_calibration(dataset):
    a = dataset["asample03"]
    assert a.camera_image.shape == (2, 3, *fx.IMAGE_HW) and a.future_image.shape == (1, 3, *fx.IMAGE_HW)
    for frame, keyframe in ((a.camera_image[0], 2), (a.camera_image[1], 3), (a.future_image[0], 4)):
        mean = frame.float().mean(dim=(1, 2))
        np.testing.assert_allclose(mean.numpy(), fx.image_colour(fx.SCENE_A, keyframe), atol=3)
    assert float(a.camera_depth_m.abs().sum()) == 0.0
    # pixel centres move from integers (nuScenes) to u + 0.5 (the library's camera model)
    np.testing.assert_allclose(a.camera_intrinsics.numpy(), [[20, 0, 16.5], [0, 20, 8.5], [0, 0, 1]])
    ext = a.camera_extrinsics.numpy()
    np.testing.assert_allclose(ext[:3, 3], fx.CAMERA_XYZ, atol=1e-6)
    # optical z -> ego forward, optical x (right) -> ego -y, optical y (down) -> ego -z
    np.testing.assert_allclose(ext[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-6)


def test_agents_interpolated_to_10_hz(dataset):
    a = dataset["asample03"]
    idx = {tok: i for i, tok in enumerate(a.agent_tokens)}
    assert set(idx) == {"inst-car", "inst-ped", "inst-cone"}
    car, ped, cone = idx["inst-car"], idx["inst-ped"], idx["inst-cone"]
    kinds = schema.AgentClass
    assert a.agent_class[[car, ped, cone]].tolist() == [kinds.VEHICLE, kinds.PEDESTRIAN, kinds.TRAFFIC_CONE]
    np.testing.assert_allclose(a.agent_size_m[car].numpy(), [4.5, 1.9, 1.6])  # (w, l, h) -> (l, w, h)
    # the car: keyframes 3..12 of 13 are in the window: frames 0..45
    assert np.flatnonzero(a.agent_present[car].numpy()).tolist() == list(range(46))
    for k in (0, 7, 45):
        t_keyframes = 3 + k / 5
        s = 20.0 + 4.0 * 0.5 * t_keyframes
        want = fx.ORIGIN_A + s * np.array([math.cos(fx.HEADING_A_RAD), math.sin(fx.HEADING_A_RAD)])
        np.testing.assert_allclose(a.agent_pose[car, k, :2].numpy(), want, atol=1e-9)
        np.testing.assert_allclose(a.agent_velocity_mps[car, k].numpy(),
                                   [4 * math.cos(math.pi / 6), 4 * math.sin(math.pi / 6)], atol=1e-9)
    assert float(a.agent_pose[car, 7, 2]) == pytest.approx(math.pi / 6)
    assert a.agent_pose[car, 46:].abs().sum() == 0  # absent frames are zeros
    # the pedestrian: keyframes 4..6 -> frames 5..15, walking +x at 2 m/s, yaw 3.0 -> -3.0 across pi
    assert np.flatnonzero(a.agent_present[ped].numpy()).tolist() == list(range(5, 16))
    assert a.agent_pose[ped, 7, :2].tolist() == pytest.approx([120.4, 180.0])
    assert float(a.agent_pose[ped, 7, 2]) == pytest.approx(3.0 + 0.4 * (2 * math.pi - 6.0))
    assert float(a.agent_pose[ped, 10, 2]) == pytest.approx(-3.0)
    np.testing.assert_allclose(a.agent_velocity_mps[ped, 5:16].numpy(), [[2.0, 0.0]] * 11)
    # the cone: one annotation (devkit velocity NaN -> 0) on keyframe 3: frame 0 only
    assert np.flatnonzero(a.agent_present[cone].numpy()).tolist() == [0]
    assert a.agent_velocity_mps[cone].abs().sum() == 0
    later = dataset["asample04"]  # the cone is not annotated in this window: left out
    assert set(later.agent_tokens) == {"inst-car", "inst-ped"}
    b = dataset["bsample03"]
    assert b.agent_tokens == ["inst-bus"] and b.agent_size_m[0].tolist() == [11.0, 2.9, 3.4]
    assert b.agent_velocity_mps.abs().max() == 0  # parked: the devkit's central difference is 0


# ------------------------------------------------------------------------------------------------
# options and errors
def test_image_size_depth_and_split_options(release, tmp_path):
    depth_root = tmp_path / "depth"
    for i in range(fx.NUM_SAMPLES[fx.SCENE_B]):
        name = f"{fx.SCENE_B}__CAM_FRONT__{fx.START_US[fx.SCENE_B] + i * fx.STEP_US}.npy"
        (depth_root / "samples" / "CAM_FRONT").mkdir(parents=True, exist_ok=True)
        np.save(depth_root / "samples" / "CAM_FRONT" / name, np.full(fx.IMAGE_HW, float(i), dtype=np.float32))
    summary = convert_nuscenes(release, version=fx.VERSION, out_dir=tmp_path / "out", image_hw=(8, 16),
                               depth_root=depth_root, splits=["val"])
    assert summary.scenes_per_split == {"val": 1}
    b = SceneDataset(tmp_path / "out")["bsample03"]
    assert b.camera_image.shape == (2, 3, 8, 16)
    assert b.camera_depth_m[:, 0, 0].tolist() == [2.0, 3.0] and b.future_depth_m[0, 0, 0] == 4.0
    np.testing.assert_allclose(b.camera_intrinsics.numpy(), [[10, 0, 8.25], [0, 10, 4.25], [0, 0, 1]])
    with pytest.raises(ConversionError, match="no depth map for camera image 'samples/CAM_FRONT/scene-0061"):
        convert_nuscenes(release, version=fx.VERSION, out_dir=tmp_path / "out2", depth_root=depth_root)


def test_max_scenes_keeps_the_first_per_split(release, tmp_path):
    summary = convert_nuscenes(release, version=fx.VERSION, out_dir=tmp_path, max_scenes=1, splits=["train"])
    assert summary.scenes_per_split == {"train": 2} and summary.num_nuscenes_scenes == 1
    index = json.loads((tmp_path / "index.json").read_text())
    assert sorted({e["log_name"] for e in index["scenes"]}) == ["scene-0061"]
    assert SceneDataset(tmp_path)[0].camera_image.shape[-2:] == (64, 112)  # defaults.IMAGE_HW_SMALL


def test_keyframe_gaps_drop_windows(tmp_path):
    release = fx.write_nuscenes_fixture(tmp_path / "release")
    table = release / fx.VERSION / "sample.json"
    samples = json.loads(table.read_text())
    for record in samples:
        if record["token"] == fx.sample_token(fx.SCENE_A, 12):
            record["timestamp"] += 500_000  # keyframes 11 -> 12 now 1.0 s apart: in both scene-A windows
    table.write_text(json.dumps(samples))
    summary = convert_nuscenes(release, version=fx.VERSION, out_dir=tmp_path / "out", image_hw=None)
    assert summary.scenes_per_split == {"val": 1}
    assert any(note.startswith("2 keyframes were dropped") for note in summary.notes)
    kept = convert_nuscenes(release, version=fx.VERSION, out_dir=tmp_path / "out2", image_hw=None,
                            max_keyframe_gap_s=1.5)
    assert kept.scenes_per_split == {"train": 2, "val": 1}


def test_clear_errors(release, tmp_path):
    with pytest.raises(ConversionError, match=r"v1.0-trainval does not exist: --dataroot must hold"):
        convert_nuscenes(release, version="v1.0-trainval", out_dir=tmp_path / "o")
    with pytest.raises(ConversionError, match="unknown split"):
        convert_nuscenes(release, version=fx.VERSION, out_dir=tmp_path / "o", splits=["test"])
    broken = fx.write_nuscenes_fixture(tmp_path / "broken")
    (broken / fx.VERSION / "sample_annotation.json").unlink()
    with pytest.raises(ConversionError, match=r"lacks the tables sample_annotation\.json"):
        convert_nuscenes(broken, version=fx.VERSION, out_dir=tmp_path / "o")
    fx.write_nuscenes_fixture(broken)
    t_us = fx.START_US[fx.SCENE_A] + 3 * fx.STEP_US  # the current frame of the first scene
    (broken / "samples" / "CAM_FRONT" / f"{fx.SCENE_A}__CAM_FRONT__{t_us}.jpg").unlink()
    with pytest.raises(ConversionError, match=r"cannot read the CAM_FRONT image of sample_data"):
        convert_nuscenes(broken, version=fx.VERSION, out_dir=tmp_path / "o")


def test_command_line(release, tmp_path, capsys):
    from explorevla_rl.convert.commands import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["convert", "nuscenes", "--dataroot", str(release), "--version", fx.VERSION,
                              "--out", str(tmp_path / "out"), "--image-size", "8", "16", "--no-progress"])
    assert args.func(args) == 0 and args.max_keyframe_gap_s is None  # the converter's MAX_KEYFRAME_GAP_S
    assert "wrote 3 scenes (train: 2, val: 1) from 2 nuScenes scenes" in capsys.readouterr().out
    assert len(SceneDataset(tmp_path / "out")) == 3
    args = parser.parse_args(["convert", "nuscenes", "--dataroot", str(tmp_path / "none"), "--version",
                              fx.VERSION, "--out", str(tmp_path / "o")])
    assert args.func(args) == 1
    assert "error: " in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# properties
@settings(max_examples=40, deadline=None)
@given(st.lists(st.booleans(), min_size=11, max_size=11),
       st.lists(st.floats(-100, 100), min_size=11, max_size=11))
def test_interpolation_hits_keyframes_and_stays_between_neighbours(annotated, values):
    annotated = np.array(annotated)
    v = np.where(annotated, np.array(values), np.nan)[:, None]  # [11, 1]
    out, present = interpolate_keyframes(v, annotated)
    assert present[::5].tolist() == annotated.tolist()  # frame 5 j is keyframe j
    np.testing.assert_allclose(out[::5][annotated, 0], v[annotated, 0])
    for k in np.flatnonzero(present):
        lo, hi = v[k // 5, 0], v[min(k // 5 + 1, 10), 0] if k % 5 else v[k // 5, 0]
        assert min(lo, hi) - 1e-9 <= out[k, 0] <= max(lo, hi) + 1e-9
    assert not out[~present].any()


@settings(max_examples=40, deadline=None)
@given(st.floats(-1e5, 1e5), st.floats(-1e5, 1e5), st.floats(-math.pi, math.pi),
       st.lists(st.tuples(st.floats(-200, 200), st.floats(-200, 200), st.floats(-math.pi, math.pi)),
                min_size=1, max_size=5))
def test_to_local_frame_preserves_distances_and_inverts(x0, y0, h0, local):
    origin = np.array([x0, y0, h0])
    local = np.array(local)
    c, s = math.cos(h0), math.sin(h0)
    world = np.stack([x0 + c * local[:, 0] - s * local[:, 1], y0 + s * local[:, 0] + c * local[:, 1],
                      local[:, 2] + h0], -1)
    back = to_local_frame(world, origin)
    np.testing.assert_allclose(back[:, :2], local[:, :2], atol=1e-6)
    dh = (back[:, 2] - local[:, 2] + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(dh, 0.0, atol=1e-9)

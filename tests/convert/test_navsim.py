"""NAVSIM windows -> scenes: every field against values worked out by hand from the fixture log.

These tests convert with the toy map excerpt of the map spec (section 7.3) standing in for the GeoPackage
query, so that they check the converter alone; `test_navsim_cli.py` runs the whole command on the real toy
GeoPackage.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch
from pyquaternion import Quaternion

from explorevla_rl import schema
from explorevla_rl.convert.navsim import SIDECAR_FILE, ConvertOptions, camera_calibration, convert_navsim
from explorevla_rl.convert.openscene import OpenSceneFormatError, interpolate_tracks, lights_10hz
from explorevla_rl.scenes.dataset import SceneDataset
from tests.convert import fixtures_openscene as fx

HW = (16, 28)
O_X, O_Y = fx.ORIGIN


def _inputs(root, *, tilt=True):
    frames = fx.build_frames(tilt=tilt)
    fx.write_log(root / "logs", frames)
    fx.write_sensors(root / "sensors", frames)
    return frames


def _convert(root, toy=None, **options):
    toy = toy or fx.ToyMap()
    options = {"split": "navtrain", "image_hw": HW, "reference": "human", **options}
    summary = convert_navsim(logs_dir=root / "logs", sensors_dir=root / "sensors", maps_root=root / "maps",
                             out_dir=root / "out", options=ConvertOptions(**options),
                             open_map=lambda maps_root, name: toy, progress=False)
    return summary, SceneDataset(root / "out", cache=False)


@pytest.fixture(scope="module")
def flat(tmp_path_factory):
    """The fixture log without ego pitch/roll, converted (navtrain, human reference)."""
    root = tmp_path_factory.mktemp("flat")
    frames = _inputs(root, tilt=False)
    toy = fx.ToyMap()
    summary, ds = _convert(root, toy)
    return {"root": root, "frames": frames, "summary": summary, "ds": ds, "toy": toy}


def truth(track: str, time_s: float) -> np.ndarray:
    """The designed global (x, y, heading) of a fixture object at recorded time ``time_s``."""
    if track == "veh":
        return np.array([O_X + 20 + 6 * time_s, O_Y + 1.0, 0.0])
    if track == "ped":
        return np.array([O_X + 30, O_Y + 6 - 0.2 * time_s, -math.pi / 2])
    if track == "bike":
        heading = (3.0 + 0.1 * time_s + math.pi) % (2 * math.pi) - math.pi
        return np.array([O_X + 10 + 2 * time_s, O_Y - 2.4, heading])
    raise KeyError(track)


def test_counts_tokens_and_sidecar(flat):
    ds, summary = flat["ds"], flat["summary"]
    starts = [0, 1, *range(3, 16)]
    assert len(ds) == summary.num_scenes == summary.num_windows == 15
    assert summary.num_gap_windows == 10
    assert ds.tokens == [fx.frame_token(s + 3) for s in starts]  # entries 3..18 are recorded frames 3..18
    side = json.loads((flat["root"] / "out" / SIDECAR_FILE).read_text())
    assert side[fx.frame_token(3)]["max_frame_gap_us"] == 500_000
    assert side[fx.frame_token(9)]["max_frame_gap_us"] == 1_000_000  # start 6 spans the dropped frame 19
    assert side[fx.frame_token(9)]["frame_tokens"][-1] == fx.frame_token(20)
    assert side[fx.frame_token(3)]["map_name"] == "us-nv-las-vegas-strip"  # OpenScene's "las_vegas"
    scene = ds[0]
    assert (scene.token, scene.log_name, scene.source, scene.data_split) == (
        fx.frame_token(3), fx.LOG_NAME, "navsim", "navtrain")


def test_ego_history_is_float64_global(flat):
    scene = flat["ds"][fx.frame_token(3)]
    assert scene.ego_pose.dtype == torch.float64
    expected = [fx.ego_planar(i) for i in range(4)]  # recorded frames 0..3
    np.testing.assert_allclose(scene.ego_pose.numpy(), expected, rtol=0, atol=1e-9)
    assert scene.ego_time_us.tolist() == [fx.T0_US + 500_000 * i for i in range(4)]
    assert int(scene.timestamp_us) == fx.T0_US + 1_500_000
    np.testing.assert_allclose(scene.ego_velocity_mps.numpy(), [[4.0 + 0.01 * i, 0.1] for i in range(4)])
    np.testing.assert_allclose(scene.ego_acceleration_mps2.numpy(), [[0.2, -0.05]] * 4)


def test_yaw_with_pitch_and_roll_is_pyquaternion_yaw(tmp_path):
    _inputs(tmp_path, tilt=True)
    _, ds = _convert(tmp_path, max_scenes=1)
    expected = [Quaternion(fx.ego_state(i)["wxyz"]).yaw_pitch_roll[0] for i in range(4)]
    np.testing.assert_allclose(ds[0].ego_pose[:, 2].numpy(), expected, rtol=0, atol=1e-15)
    assert abs(expected[0] - fx.ego_planar(0)[2]) > 1e-5  # with roll and pitch, not the heading itself


def test_command_from_the_current_frame(flat):
    ds = flat["ds"]
    assert int(ds[fx.frame_token(3)].command) == schema.Command.STRAIGHT
    left = ds[fx.frame_token(fx.LEFT_ENTRY)]  # current frame = entry 10 (start 7)
    assert int(left.command) == schema.Command.LEFT and left.command_text == "turn left"


def test_expert_is_the_future_in_the_current_rear_axle_frame(flat):
    scene = flat["ds"][fx.frame_token(3)]
    x0, y0, h0 = fx.ego_planar(3)
    rows = []
    for i in range(4, 12):  # entries 4..11, recorded 4..11
        x, y, h = fx.ego_planar(i)
        dx, dy = x - x0, y - y0
        rows.append([math.cos(h0) * dx + math.sin(h0) * dy, -math.sin(h0) * dx + math.cos(h0) * dy, h - h0])
    np.testing.assert_allclose(scene.expert_poses.numpy(), rows, rtol=0, atol=1e-9)
    assert bool(scene.has_expert)
    # human reference: the expert itself at 0.5 s
    np.testing.assert_array_equal(scene.reference_poses.numpy(), scene.expert_poses.numpy())
    assert float(scene.reference_interval_s) == 0.5


def test_camera_frames_intrinsics_and_extrinsics(flat):
    scene = flat["ds"][fx.frame_token(3)]
    assert scene.camera_image.shape == (2, 3, *HW) and scene.future_image.shape == (1, 3, *HW)
    for token, current in ((fx.frame_token(3), 3), (fx.frame_token(9), 9), (fx.frame_token(10), 10)):
        # overlapping windows share decoded frames: each still gets its own previous/current/next frame
        s = flat["ds"][token]
        for image, entry in ((s.camera_image[0], current - 1), (s.camera_image[1], current),
                             (s.future_image[0], current + 1)):
            colour = torch.tensor(fx.camera_colour(entry), dtype=torch.float32)[:, None, None]
            assert (image.float() - colour).abs().max() <= 3  # JPEG of a solid colour
    # K: f = 100, c = (99.5, 59.5) at 200 x 120 -> s = (28 / 200, 16 / 120); c' = (c + 0.5) s
    np.testing.assert_allclose(scene.camera_intrinsics.numpy(),
                               [[14.0, 0.0, 14.0], [0.0, 100 * 16 / 120, 8.0], [0.0, 0.0, 1.0]], rtol=1e-6)
    # camera -> rear axle = lidar2ego (yaw 0.1, t (1.5, 0, 1.8)) @ sensor2lidar (optical axes,
    # t (0.5, 0, 0.2))
    c, s = math.cos(0.1), math.sin(0.1)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    expected = np.eye(4)
    expected[:3, :3] = rz @ fx.CAM_TO_LIDAR_R
    expected[:3, 3] = [1.5 + 0.5 * c, 0.5 * s, 2.0]
    np.testing.assert_allclose(scene.camera_extrinsics.numpy(), expected, atol=1e-6)
    assert scene.camera_extrinsics[:3, 2].tolist() == pytest.approx([c, s, 0.0], abs=1e-6)  # looks forward
    assert scene.camera_depth_m.shape == (2, *HW) and float(scene.camera_depth_m.abs().max()) == 0.0


def test_agents_at_10hz_match_the_designed_tracks(flat):
    scene = flat["ds"][fx.frame_token(3)]  # keyframes: entries 3..13 = recorded 3..13, t = 1.5 + k * 0.1
    assert scene.agent_tokens == ["veh", "ped", "bike", "cone"]
    assert scene.agent_class.tolist() == [schema.AgentClass.VEHICLE, schema.AgentClass.PEDESTRIAN,
                                          schema.AgentClass.BICYCLE, schema.AgentClass.TRAFFIC_CONE]
    np.testing.assert_allclose(scene.agent_size_m.numpy(),
                               [[4.5, 2.0, 1.6], [0.8, 0.8, 1.8], [1.8, 0.6, 1.5], [0.3, 0.3, 0.7]])
    assert scene.agent_pose.dtype == torch.float64 and scene.agent_present.all()
    for a, track in enumerate(["veh", "ped", "bike"]):
        expected = np.stack([truth(track, 1.5 + 0.1 * k) for k in range(51)])
        got = scene.agent_pose[a].numpy()
        np.testing.assert_allclose(got[:, :2], expected[:, :2], rtol=0, atol=1e-9)  # ped: across entry 10
        dh = (got[:, 2] - expected[:, 2] + math.pi) % (2 * math.pi) - math.pi
        assert np.abs(dh).max() < 1e-9  # the bike turns through +-pi without sweeping back through 0
    # the cone is seen at entry 8 only: a frozen box for all 51 frames
    np.testing.assert_allclose(scene.agent_pose[3].numpy(), [[O_X + 45, O_Y - 3, 0.2]] * 51, atol=1e-9)


def test_velocities_navsim_reading_and_lidar_reading(flat, tmp_path):
    scene = flat["ds"][fx.frame_token(3)]
    # the pickle's velocity is in the lidar frame (lidar2ego yaw 0.1); NAVSIM reads it as ego-frame, so the
    # global velocity comes out rotated by -0.1 rad
    c, s = math.cos(0.1), math.sin(0.1)
    np.testing.assert_allclose(scene.agent_velocity_mps[0].numpy(), [[6 * c, -6 * s]] * 51, atol=1e-9)
    np.testing.assert_allclose(scene.agent_velocity_mps[1].numpy(), [[-0.2 * s, -0.2 * c]] * 51, atol=1e-9)
    assert float(scene.agent_velocity_mps[3].abs().max()) == 0.0  # cones are static: no velocity
    _inputs(tmp_path, tilt=False)
    _, ds = _convert(tmp_path, max_scenes=1, velocity_frame="lidar")
    np.testing.assert_allclose(ds[0].agent_velocity_mps[0].numpy(), [[6.0, 0.0]] * 51, atol=1e-9)


def test_windows_over_a_dropped_frame_keep_navsim_nominal_times(flat):
    scene = flat["ds"][fx.frame_token(9)]  # start 6: keyframes entries 9..19, entry 19 is recorded 20
    veh = scene.agent_pose[scene.agent_tokens.index("veh")].numpy()
    assert veh[45, 0] == pytest.approx(O_X + 20 + 6 * 9.0, abs=1e-9)  # entry 18 = recorded 18 (t = 9 s)
    assert veh[50, 0] == pytest.approx(O_X + 20 + 6 * 10.0, abs=1e-9)  # entry 19 = recorded 20 (t = 10 s)
    assert veh[48, 0] == pytest.approx(O_X + 74 + 0.6 * 6, abs=1e-9)  # 3 / 5 of the way, as NAVSIM does


def test_tilted_ego_boxes_are_read_planar_as_navsim(tmp_path):
    frames = _inputs(tmp_path, tilt=True)
    _, ds = _convert(tmp_path, max_scenes=1)
    veh = ds[0].agent_pose[0].numpy()
    box = frames[3]["anns"]["gt_boxes"][0]
    x, y, h = fx.ego_state(3)["xyz"][0], fx.ego_state(3)["xyz"][1], ds[0].ego_pose[3, 2].item()
    planar = [x + math.cos(h) * box[0] - math.sin(h) * box[1],
              y + math.sin(h) * box[0] + math.cos(h) * box[1]]
    np.testing.assert_allclose(veh[0, :2], planar, rtol=0, atol=1e-9)
    assert np.abs(veh[0, :2] - truth("veh", 1.5)[:2]).max() < 0.2  # pitch 0.01, roll 0.02: cm-level offset


def test_map_route_and_lights(flat):
    scene = flat["ds"][fx.frame_token(3)]
    toy = fx.ToyMapExcerpt()
    assert scene.polygon_tokens == toy.polygon_tokens
    assert scene.polygon_layer.tolist() == toy.polygon_layer
    assert scene.polygon_on_route.tolist() == toy.polygon_on_route
    np.testing.assert_array_equal(scene.polygon_xy[0, :4].numpy(), toy.polygon_xy[0])
    assert scene.polygon_xy.dtype == torch.float64 and scene.polygon_num_vertices.tolist() == [4] * 6
    np.testing.assert_array_equal(scene.centerline.numpy(), toy.centerline)
    call = flat["toy"].calls[0]
    assert call["route"] == fx.ROUTE and call["radius_m"] == 100.0
    np.testing.assert_allclose(call["ego_pose"], scene.ego_pose[3].numpy(), rtol=0, atol=0)
    # connector 3000 is red in entries 0..9: keyframes 0..6 of this scene -> frames 0..34; 9999 is off the map
    assert scene.light_polygon_index.tolist() == [4]
    assert scene.light_red[0].tolist() == [True] * 35 + [False] * 16
    later = flat["ds"][fx.frame_token(8)]  # keyframes entries 8..18: red at entries 8, 9 -> frames 0..9
    assert later.light_red[0].tolist() == [True] * 10 + [False] * 41


def test_depth_maps_are_read_per_frame(tmp_path):
    frames = _inputs(tmp_path)
    depth_root = tmp_path / "depth"
    for i, f in enumerate(frames[:5]):
        path = depth_root / f["cams"]["CAM_F0"]["data_path"]
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path.with_suffix(".npy"), np.full((60, 100), 10.0 + i, dtype=np.float32))
    _, ds = _convert(tmp_path, max_scenes=1, depth_root=depth_root)
    assert ds[0].camera_depth_m[:, 0, 0].tolist() == [12.0, 13.0]
    assert float(ds[0].future_depth_m[0, 5, 5]) == 14.0
    np.save(depth_root / frames[3]["cams"]["CAM_F0"]["data_path"].replace(".jpg", ".npy"),
            np.zeros((2, 2, 2), dtype=np.float32))
    with pytest.raises(ValueError, match=r"a \.npy depth map must be a 2-D float array"):
        _convert(tmp_path, max_scenes=1, depth_root=depth_root)


def test_png_depth_maps_are_millimetres_resized(tmp_path):
    frames = _inputs(tmp_path)
    fx.write_depth_maps(tmp_path / "depth", frames)
    _, ds = _convert(tmp_path, max_scenes=1, depth_root=tmp_path / "depth")
    depth = ds[0].camera_depth_m.numpy()  # [2, 16, 28]: entries 2 and 3
    # nearest-exact row r of 16 samples source row floor((r + 0.5) * 120 / 16) of the 60 m .. 2 m ramp
    src = np.floor((np.arange(16) + 0.5) * 120 / 16).astype(int)
    ramp = 60.0 - 58.0 * src / 119
    np.testing.assert_allclose(depth[1, :, 0], np.round((ramp + 0.3) * 1000) / 1000, atol=1e-4)
    np.testing.assert_allclose(depth[0, :, 5], np.round((ramp + 0.2) * 1000) / 1000, atol=1e-4)


def test_filters_max_scenes_gap_and_tokens(tmp_path):
    _inputs(tmp_path)
    summary, ds = _convert(tmp_path, max_frame_gap_us=600_000)
    assert len(ds) == 5 and summary.num_dropped_for_gap == 10
    shutil.rmtree(tmp_path / "out")
    _, ds = _convert(tmp_path, tokens=frozenset({fx.frame_token(6), "not-a-token"}))
    assert ds.tokens == [fx.frame_token(6)]
    shutil.rmtree(tmp_path / "out")
    _, ds = _convert(tmp_path, split="navmini")
    assert ds.tokens == [fx.frame_token(3), fx.frame_token(17)]
    with pytest.raises(ValueError, match=r"no scene in 1 logs .* passes the 'navtrain' filter"):
        _convert(tmp_path, tokens=frozenset({"nothing"}))


def test_missing_sensor_file_names_log_frame_key_and_folder(tmp_path):
    frames = _inputs(tmp_path)
    (tmp_path / "sensors" / frames[2]["cams"]["CAM_F0"]["data_path"]).unlink()
    with pytest.raises(OpenSceneFormatError, match=r"\.pkl, frame 2: key cams\.CAM_F0\.data_path names "
                                                   r"'.*\.jpg', which is not a file under --sensors"):
        _convert(tmp_path)


def test_unknown_class_and_bad_command_are_named(tmp_path):
    frames = fx.build_frames()
    frames[3]["anns"]["gt_names"] = np.array(["truck", *frames[3]["anns"]["gt_names"][1:]])
    fx.write_log(tmp_path / "logs", frames)
    fx.write_sensors(tmp_path / "sensors", frames)
    with pytest.raises(OpenSceneFormatError,
                       match=r"frame 3: key anns.gt_names holds unknown object classes \['truck'\]"):
        _convert(tmp_path)
    frames = fx.build_frames()
    frames[3]["driving_command"] = np.array([0, 1, 0])
    fx.write_log(tmp_path / "logs", frames)
    with pytest.raises(OpenSceneFormatError,
                       match=r"frame 3: key driving_command has shape \(3,\), expected \(4,\)"):
        _convert(tmp_path)


def test_interpolation_and_lights_by_hand():
    empty_b, empty_v = [np.zeros((0, 7))], [np.zeros((0, 3))]
    box = np.array([[1.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.5]])
    # seen at keyframes 2 and 4 (1.0 s, 2.0 s), in an ego frame at (10, 0, pi/2)
    tracks = interpolate_tracks(
        boxes=empty_b * 2 + [box] + empty_b + [box + np.array([[2.0, 0, 0, 0, 0, 0, 0]])] + empty_b * 6,
        names=[[]] * 2 + [["pedestrian"]] + [[]] + [["pedestrian"]] + [[]] * 6,
        velocities=empty_v * 2 + [np.array([[1.0, 0.0, 0.0]])] + empty_v + [np.array([[3.0, 0.0, 0.0]])]
        + empty_v * 6,
        track_tokens=[[]] * 2 + [["p"]] + [[]] + [["p"]] + [[]] * 6,
        ego_poses=np.tile([10.0, 0.0, math.pi / 2], (11, 1)))
    assert tracks.present[0].nonzero()[0].tolist() == list(range(10, 21))
    np.testing.assert_allclose(tracks.pose[0, 10], [8.0, 1.0, 0.5 + math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(tracks.pose[0, 15], [8.0, 2.0, 0.5 + math.pi / 2], atol=1e-12)  # midway
    np.testing.assert_allclose(tracks.velocity_mps[0, 15], [0.0, 2.0], atol=1e-12)
    assert tracks.pose[0, 9].tolist() == [0.0, 0.0, 0.0] and not tracks.present[0, 21]
    index, red, ids = lights_10hz([[(7, True)]] * 3 + [[(7, False), (8, True)]] * 8, {"7": 2, "5": 0})
    assert ids == ["7"] and index.tolist() == [2] and red[0].tolist() == [True] * 15 + [False] * 36
    k, _ = camera_calibration({"cams": {"CAM_F0": {"cam_intrinsic": np.eye(3) * [10, 10, 1] + [[0, 0, 4.5],
                               [0, 0, 2.5], [0, 0, 0]], "sensor2lidar_rotation": np.eye(3),
                               "sensor2lidar_translation": np.zeros(3)}},
                               "lidar2ego_rotation": [1, 0, 0, 0], "lidar2ego_translation": np.zeros(3)},
                              (6, 10), (3, 5))
    np.testing.assert_allclose(k, [[5.0, 0.0, 2.5], [0.0, 5.0, 1.5], [0.0, 0.0, 1.0]])

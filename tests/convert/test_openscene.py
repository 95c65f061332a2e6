"""OpenScene pickles: loading and checks, NAVSIM's windowing (parity with its rule), frame geometry."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from pyquaternion import Quaternion

from explorevla_rl.convert.openscene import (
    SPLIT_FILTERS,
    OpenSceneFormatError,
    ego_pose,
    load_log,
    log_files,
    quaternion_matrix,
    quaternion_yaw,
    to_global,
    to_local,
    window_log,
)
from tests.convert import fixtures_openscene as fx


def navsim_filter_scenes(frames, num_history=4, num_future=10, frame_interval=None, has_route=True):
    """NAVSIM's ``filter_scenes`` rule for one log, written out as its loop (the parity reference)."""
    num_frames = num_history + num_future
    frame_interval = num_frames if frame_interval is None else frame_interval
    out = {}
    for frame_list in [frames[i:i + num_frames] for i in range(0, len(frames), frame_interval)]:
        if len(frame_list) < num_frames:
            continue
        if has_route and len(frame_list[num_history - 1]["roadblock_ids"]) == 0:
            continue
        out[frame_list[num_history - 1]["token"]] = frame_list
    return out


@pytest.fixture(scope="module")
def frames():
    return fx.build_frames()


def test_fixture_log_has_the_documented_shape(frames):
    assert len(frames) == 29
    steps = np.diff([f["timestamp"] for f in frames])
    assert steps.tolist() == [500_000] * 18 + [1_000_000] + [500_000] * 9
    assert frames[fx.EMPTY_ROUTE_ENTRY]["roadblock_ids"] == []


@pytest.mark.parametrize("split", sorted(SPLIT_FILTERS))
def test_windows_match_navsim_filter(frames, split):
    f = SPLIT_FILTERS[split]
    expected = navsim_filter_scenes(frames, f.num_history_frames, f.num_future_frames, f.frame_interval)
    windows = window_log(frames, f)
    assert [w.token for w in windows] == list(expected)
    for w in windows:
        assert [x["token"] for x in w.frames] == [x["token"] for x in expected[w.token]]


def test_window_counts_tokens_and_gaps_by_hand(frames):
    # navtrain: starts 0..15 (29 - 14 + 1 = 16), start 2 has an empty route at its current frame (entry 5)
    windows = window_log(frames, SPLIT_FILTERS["navtrain"])
    assert [w.start for w in windows] == [0, 1, *list(range(3, 16))]
    assert windows[0].token == fx.frame_token(3) and windows[-1].token == fx.frame_token(18)
    # the gap lies between entries 18 and 19: windows starting at 6..15 span it
    assert [w.start for w in windows if w.max_frame_gap_us == 1_000_000] == list(range(6, 16))
    assert {w.max_frame_gap_us for w in windows if w.start < 6} == {500_000}
    # navmini / mini: non-overlapping windows of 14, starts 0 and 14 (28 leaves a 1-frame tail)
    assert [w.start for w in window_log(frames, SPLIT_FILTERS["navmini"])] == [0, 14]
    only = window_log(frames, SPLIT_FILTERS["navtrain"], tokens={fx.frame_token(8)})
    assert [w.start for w in only] == [5]


def test_yaw_matches_pyquaternion_with_pitch_and_roll():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    expected = [Quaternion(*row).yaw_pitch_roll[0] for row in q]
    np.testing.assert_allclose(quaternion_yaw(q), expected, rtol=0, atol=1e-12)
    for row in q[:5]:
        np.testing.assert_allclose(quaternion_matrix(row), Quaternion(*row).rotation_matrix, atol=1e-12)


def test_ego_pose_is_float64_global(frames):
    pose = ego_pose(frames[3])
    assert pose.dtype == np.float64
    assert pose[0] == fx.ORIGIN[0] + 2.0 + 4.0 * 1.5 and pose[1] == fx.ego_planar(3)[1]
    assert pose[2] == pytest.approx(Quaternion(fx.ego_state(3)["wxyz"]).yaw_pitch_roll[0], abs=1e-15)


def test_local_global_round_trip_and_hand_values():
    origin = np.array([664010.0, 3999000.0, math.pi / 2])
    local = to_local(origin, np.array([[664010.0, 3999005.0, math.pi]]))
    np.testing.assert_allclose(local, [[5.0, 0.0, math.pi / 2]], atol=1e-9)
    poses = np.array([[664020.5, 3999001.25, -3.0], [664000.0, 3998990.0, 3.1]])
    np.testing.assert_allclose(to_global(origin, to_local(origin, poses)), poses, atol=1e-9)


def _write(tmp_path, frames):
    path = tmp_path / "log.pkl"
    path.write_bytes(pickle.dumps(frames))
    return path


def test_load_log_reads_the_pickle(tmp_path, frames):
    loaded = load_log(fx.write_log(tmp_path, frames))
    assert len(loaded) == 29 and loaded[3]["token"] == frames[3]["token"]
    assert log_files(tmp_path) == [tmp_path / f"{fx.LOG_NAME}.pkl"]


def test_missing_camera_key_names_file_frame_and_key(tmp_path):
    frames = fx.build_frames()
    del frames[7]["cams"]["CAM_L2"]
    with pytest.raises(OpenSceneFormatError, match=r"log\.pkl, frame 7: key cams\.CAM_L2 is missing; every"):
        load_log(_write(tmp_path, frames))


def test_non_str_lidar_path_is_refused(tmp_path):
    from pathlib import PurePosixPath

    frames = fx.build_frames()
    frames[2]["lidar_path"] = PurePosixPath(frames[2]["lidar_path"])
    with pytest.raises(OpenSceneFormatError,
                       match=r"frame 2: key lidar_path must be a str .* got PurePosixPath"):
        load_log(_write(tmp_path, frames))


def test_log_without_annotations_is_refused(tmp_path):
    frames = fx.build_frames()
    for f in frames:
        del f["anns"]
    with pytest.raises(OpenSceneFormatError, match=r"frame 0: key anns is missing: this log has no box"):
        load_log(_write(tmp_path, frames))
    assert len(load_log(_write(tmp_path, frames), require_annotations=False)) == 29


def test_disagreeing_annotations_and_bad_pickles(tmp_path):
    frames = fx.build_frames()
    frames[4]["anns"]["track_tokens"] = frames[4]["anns"]["track_tokens"][:-1]
    with pytest.raises(OpenSceneFormatError, match=r"frame 4: key anns disagree: 3 names"):
        load_log(_write(tmp_path, frames))
    bad = tmp_path / "cut.pkl"
    bad.write_bytes(pickle.dumps(fx.build_frames())[:100])
    with pytest.raises(OpenSceneFormatError, match=r"cut\.pkl: is not a readable OpenScene pickle"):
        load_log(bad)
    (tmp_path / "dict.pkl").write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(OpenSceneFormatError, match="holds a dict, expected a list of frame dicts"):
        load_log(tmp_path / "dict.pkl")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="holds no OpenScene log"):
        log_files(empty)
    with pytest.raises(FileNotFoundError, match="no OpenScene log folder at"):
        log_files(tmp_path / "absent")


def test_vectorized_interpolation_equals_the_per_track_loop():
    from explorevla_rl.convert.openscene import interpolate_tracks

    rng = np.random.default_rng(3)
    names = ("vehicle", "pedestrian", "bicycle")
    seen = rng.random((12, 11)) < 0.6  # 12 tracks with random sightings (gaps, single sightings)
    seen[0] = False
    seen[0, 7] = True  # one single sighting
    base = rng.normal(size=(12, 7)) * [20, 20, 1, 1, 1, 1, 3]
    boxes, velocities, tokens, classes = [], [], [], []
    for k in range(11):
        rows = np.flatnonzero(seen[:, k])
        b = base[rows] + k * np.array([1.0, 0.5, 0, 0, 0, 0, 0.9])  # headings turn past +-pi
        b[:, 3:6] = np.abs(b[:, 3:6]) + 0.5
        boxes.append(b)
        velocities.append(rng.normal(size=(len(rows), 3)))
        tokens.append([f"t{r}" for r in rows])
        classes.append([names[r % 3] for r in rows])
    ego = np.column_stack([664000 + rng.normal(size=11), 3999000 + rng.normal(size=11), rng.normal(size=11)])
    tracks = interpolate_tracks(boxes=boxes, names=classes, velocities=velocities, track_tokens=tokens,
                                ego_poses=ego)
    expected = fx.navsim_track_loop(boxes, velocities, tokens, ego)
    assert tracks.tokens == list(expected)
    for a, token in enumerate(tracks.tokens):
        present, values = expected[token]
        assert tracks.present[a].tolist() == present.tolist(), token
        np.testing.assert_allclose(tracks.pose[a, present, :2], values[present, :2], rtol=0, atol=1e-6)
        dh = (tracks.pose[a, present, 2] - values[present, 2] + math.pi) % (2 * math.pi) - math.pi
        assert np.abs(dh).max() < 1e-9
        np.testing.assert_allclose(tracks.velocity_mps[a, present], values[present, 3:], atol=1e-9)


def test_bad_shapes_and_time_order_are_named(tmp_path):
    frames = fx.build_frames()
    frames[6]["cams"]["CAM_F0"]["cam_intrinsic"] = np.eye(4)
    with pytest.raises(OpenSceneFormatError,
                       match=r"frame 6: key cams\.CAM_F0\.cam_intrinsic has shape \(4, 4\), expected \(3, "):
        load_log(_write(tmp_path, frames))
    frames = fx.build_frames()
    frames[1]["ego2global_rotation"] = frames[1]["ego2global_rotation"][:3]
    with pytest.raises(OpenSceneFormatError, match=r"frame 1: key ego2global_rotation has shape \(3,\)"):
        load_log(_write(tmp_path, frames))
    frames = fx.build_frames()
    frames[9]["timestamp"] = frames[8]["timestamp"]
    with pytest.raises(OpenSceneFormatError, match=r"frame 9: key timestamp is .* not after the previous"):
        load_log(_write(tmp_path, frames))

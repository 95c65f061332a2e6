"""OpenScene log pickles: reading and checking the frame dicts, NAVSIM's scene windows, frame geometry.

An OpenScene log (``meta_datas/<split>/<log_name>.pkl``) is a pickled list of frame dicts at 2 Hz, one per
nuPlan ``lidar_pc`` sample that had every sensor file (frames with a missing file were dropped, which leaves
time gaps). NAVSIM cuts a log into scenes of ``num_history + num_future`` consecutive *list entries*
(never checking timestamps) and names each scene by the token of its last history frame.

* `load_log` reads one pickle and checks the keys every frame needs (`OpenSceneFormatError` names file,
  frame and key);
* `window_log` cuts it exactly as NAVSIM's ``filter_scenes`` does for a `SplitFilter`, and records the
  largest time gap inside each window (`Window.max_frame_gap_us`);
* `ego_pose`, `quaternion_yaw`, `quaternion_matrix`, `to_local`, `to_global` are the frame geometry
  (float64 throughout: UTM coordinates are ~4e6 m);
* `interpolate_tracks` and `lights_10hz` resample the 2 Hz boxes and traffic lights of 0..5 s to the
  scenes' 51 frames at 10 Hz, as NAVSIM's metric cache does.

Example:
    >>> from explorevla_rl.convert.openscene import SPLIT_FILTERS, window_log
    >>> frames = [{"token": f"{i:016x}", "timestamp": 500_000 * i, "roadblock_ids": ["1"]} for i in range(20)]
    >>> windows = window_log(frames, SPLIT_FILTERS["navtrain"])
    >>> len(windows), windows[0].token, windows[0].max_frame_gap_us
    (7, '0000000000000003', 500000)
    >>> len(window_log(frames, SPLIT_FILTERS["navmini"]))   # non-overlapping windows of 14
    1
    >>> import numpy as np
    >>> from explorevla_rl.convert.openscene import interpolate_tracks
    >>> box = lambda x: np.array([[x, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])  # seen at 0 s and 0.5 s only
    >>> empty = 9 * [np.zeros((0, 7))]
    >>> tracks = interpolate_tracks(
    ...     boxes=[box(0.0), box(5.0)] + empty, names=[["vehicle"]] * 2 + 9 * [[]],
    ...     velocities=[np.array([[10.0, 0.0, 0.0]])] * 2 + 9 * [np.zeros((0, 3))],
    ...     track_tokens=[["a"]] * 2 + 9 * [[]], ego_poses=np.zeros((11, 3)))
    >>> tracks.pose[0, :6, 0].tolist(), int(tracks.present[0].sum())
    ([0.0, 1.0, 2.0, 3.0, 4.0, 5.0], 6)
"""

from __future__ import annotations

import itertools
import math
import os
import pickle
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from explorevla_rl import schema
from explorevla_rl.angles import principal_value

__all__ = [
    "CAMERA_NAMES",
    "NUM_KEYFRAMES",
    "SPLIT_FILTERS",
    "OpenSceneFormatError",
    "SplitFilter",
    "Tracks",
    "Window",
    "ego_pose",
    "interpolate_tracks",
    "lights_10hz",
    "load_log",
    "log_files",
    "quaternion_matrix",
    "quaternion_yaw",
    "to_global",
    "to_local",
    "window_log",
]

#: the 8 cameras every OpenScene frame carries (NAVSIM's ``Cameras.from_camera_dict`` reads each one)
CAMERA_NAMES = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
#: keys of a frame dict the converter reads (``anns`` is checked separately: absent in the private test set)
FRAME_KEYS = (
    "token", "timestamp", "log_name", "scene_token", "map_location", "roadblock_ids", "lidar_path",
    "lidar2ego_translation", "lidar2ego_rotation", "ego2global_translation", "ego2global_rotation",
    "ego_dynamic_state", "traffic_lights", "driving_command", "cams",
)
CAMERA_KEYS = ("data_path", "sensor2lidar_rotation", "sensor2lidar_translation", "cam_intrinsic")
_FRAME_SHAPES = {"lidar2ego_translation": (3,), "lidar2ego_rotation": (4,), "ego2global_translation": (3,),
                 "ego2global_rotation": (4,), "ego_dynamic_state": (4,), "driving_command": (4,)}
_CAMERA_SHAPES = {"sensor2lidar_rotation": (3, 3), "sensor2lidar_translation": (3,), "cam_intrinsic": (3, 3)}
KEYFRAME_STEPS = round(schema.POSE_INTERVAL_S / schema.CONTEXT_INTERVAL_S)  # 10 Hz frames per 2 Hz frame: 5
NUM_KEYFRAMES = (schema.NUM_CONTEXT_FRAMES - 1) // KEYFRAME_STEPS + 1  # 2 Hz frames over 0..5 s: 11
ANNOTATION_KEYS = ("gt_boxes", "gt_names", "gt_velocity_3d", "track_tokens")


class OpenSceneFormatError(ValueError):
    """An OpenScene pickle (or a sensor file it names) that cannot be converted.

    Attributes:
        file: the pickle (or sensor file) concerned.
        problem: what is wrong and what to do about it.
        frame: index of the frame in the pickle's list (``None`` for the whole file).
        key: the frame key concerned (``"cams.CAM_F0.data_path"``), or ``None``.

    Example:
        >>> err = OpenSceneFormatError("logs/a.pkl", "is missing; every frame needs all 8 cameras",
        ...                            frame=3, key="cams.CAM_F0")
        >>> print(err)
        logs/a.pkl, frame 3: key cams.CAM_F0 is missing; every frame needs all 8 cameras
    """

    def __init__(self, file: str | os.PathLike, problem: str, *, frame: int | None = None,
                 key: str | None = None) -> None:
        self.file = str(file)
        self.problem = problem
        self.frame = frame
        self.key = key
        where = self.file if frame is None else f"{self.file}, frame {frame}"
        super().__init__(f"{where}: {'' if key is None else f'key {key} '}{problem}")

    def __reduce__(self):  # keep the keyword-only fields through pickling (process pools)
        return (_rebuild, (self.file, self.problem, self.frame, self.key))


def _rebuild(file, problem, frame, key) -> OpenSceneFormatError:
    return OpenSceneFormatError(file, problem, frame=frame, key=key)


@dataclass(frozen=True)
class SplitFilter:
    """NAVSIM's ``SceneFilter`` settings for one split (``scene_filter/*.yaml``).

    ``frame_interval`` is the stride between window starts (NAVSIM's ``null`` means the window length:
    non-overlapping windows); ``data_split`` is the OpenScene split whose logs the filter reads.

    Example:
        >>> f = SPLIT_FILTERS["navmini"]
        >>> f.data_split, f.num_frames, f.stride, SPLIT_FILTERS["navtrain"].stride
        ('mini', 14, 14, 1)
    """

    data_split: str
    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None
    has_route: bool = True

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @property
    def stride(self) -> int:
        return self.num_frames if self.frame_interval is None else self.frame_interval


SPLIT_FILTERS = {
    "navtrain": SplitFilter("trainval", frame_interval=1),
    "navtest": SplitFilter("test", frame_interval=1),
    "navmini": SplitFilter("mini"),
    "trainval": SplitFilter("trainval"),
    "test": SplitFilter("test"),
    "mini": SplitFilter("mini"),
}


@dataclass
class Window:
    """One NAVSIM scene: ``num_history + num_future`` consecutive frames of a log.

    ``token`` is the token of the last history frame (NAVSIM's ``initial_token``); ``max_frame_gap_us`` is
    the largest timestamp step inside the window (500 000 without dropped frames).

    Example:
        >>> frames = [{"token": str(i), "timestamp": 500_000 * i, "roadblock_ids": ["1"]} for i in range(14)]
        >>> w = window_log(frames, SPLIT_FILTERS["navtest"])[0]
        >>> w.token, w.current["token"], len(w.frames)
        ('3', '3', 14)
    """

    log_file: str
    start: int
    frames: list[dict]
    num_history_frames: int
    token: str
    max_frame_gap_us: int

    @property
    def current(self) -> dict:
        return self.frames[self.num_history_frames - 1]


def log_files(logs_dir: str | os.PathLike) -> list[Path]:
    """The ``*.pkl`` logs of a folder, sorted by name (NAVSIM's order); an error says where it looked."""
    root = Path(logs_dir)
    if not root.is_dir():
        raise FileNotFoundError(
            f"no OpenScene log folder at {root}: pass --logs openscene-v1.1/meta_datas/<split> "
            "(the folder of <log_name>.pkl files)"
        )
    files = sorted(root.glob("*.pkl"))
    if not files:
        raise FileNotFoundError(f"{root} holds no OpenScene log (*.pkl): pass the meta_datas/<split> folder")
    return files


def load_log(path: str | os.PathLike, *, require_annotations: bool = True) -> list[dict]:
    """The frame dicts of one OpenScene pickle, each checked for the keys the converter reads.

    The file is unpickled (OpenScene ships its logs as pickles): a crafted file runs its code here, so
    read only logs from a trusted source.

    Raises:
        OpenSceneFormatError: the file is not a pickled list of dicts, a frame lacks a key (a camera, a
            camera field, ``anns`` when ``require_annotations``), or ``lidar_path`` / a camera
            ``data_path`` is not a str. The message names the file, the frame index and the key.
    """
    path = Path(path)
    try:
        with path.open("rb") as fh:
            frames = pickle.load(fh)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError, ValueError) as err:
        raise OpenSceneFormatError(
            path, f"is not a readable OpenScene pickle ({type(err).__name__}: {err}); re-download the log"
        ) from err
    if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
        raise OpenSceneFormatError(
            path, f"holds a {type(frames).__name__}, expected a list of frame dicts (an OpenScene log)"
        )
    for i, frame in enumerate(frames):
        _check_frame(path, i, frame, require_annotations)
        if i and int(frame["timestamp"]) <= int(frames[i - 1]["timestamp"]):
            raise OpenSceneFormatError(
                path, f"is {frame['timestamp']}, not after the previous frame's "
                f"{frames[i - 1]['timestamp']}; a log lists its frames in time order (microseconds)",
                frame=i, key="timestamp")
    return frames


def _check_frame(path: Path, i: int, frame: dict, require_annotations: bool) -> None:
    for key in FRAME_KEYS:
        if key not in frame:
            raise OpenSceneFormatError(path, "is missing (an OpenScene v1.1 frame has it)", frame=i, key=key)
    if not isinstance(frame["lidar_path"], str):
        raise OpenSceneFormatError(
            path, "must be a str (a path relative to the sensor root), got "
            f"{type(frame['lidar_path']).__name__}; convert it with str() when writing the pickle",
            frame=i, key="lidar_path")
    for key, shape in _FRAME_SHAPES.items():
        if np.shape(frame[key]) != shape:
            raise OpenSceneFormatError(
                path, f"has shape {np.shape(frame[key])}, expected {shape}", frame=i, key=key)
    cams = frame["cams"]
    for name in CAMERA_NAMES:
        if not isinstance(cams, dict) or name not in cams:
            raise OpenSceneFormatError(
                path, f"is missing; every frame needs all 8 cameras {list(CAMERA_NAMES)} (NAVSIM reads "
                "each one)", frame=i, key=f"cams.{name}")
        for key in CAMERA_KEYS:
            if key not in cams[name]:
                raise OpenSceneFormatError(path, "is missing", frame=i, key=f"cams.{name}.{key}")
        for key, shape in _CAMERA_SHAPES.items():
            if np.shape(cams[name][key]) != shape:
                raise OpenSceneFormatError(path, f"has shape {np.shape(cams[name][key])}, expected {shape}",
                                           frame=i, key=f"cams.{name}.{key}")
        if not isinstance(cams[name]["data_path"], str):
            raise OpenSceneFormatError(
                path, f"must be a str, got {type(cams[name]['data_path']).__name__}", frame=i,
                key=f"cams.{name}.data_path")
    if not require_annotations:
        return
    anns = frame.get("anns")
    if not isinstance(anns, dict):
        raise OpenSceneFormatError(
            path, "is missing: this log has no box annotations (a private-test log written with --is-test); "
            "agents, the expert check and the PDM context need them", frame=i, key="anns")
    for key in ANNOTATION_KEYS:
        if key not in anns:
            raise OpenSceneFormatError(path, "is missing", frame=i, key=f"anns.{key}")
    n = len(anns["gt_names"])
    if np.shape(anns["gt_boxes"]) not in ((n, 7), (0,)) or len(anns["track_tokens"]) != n:
        raise OpenSceneFormatError(
            path, f"disagree: {n} names, boxes of shape {np.shape(anns['gt_boxes'])}, "
            f"{len(anns['track_tokens'])} track tokens; each box needs (x, y, z, l, w, h, yaw), a name and "
            "a track token", frame=i, key="anns")


def window_log(frames: Sequence[dict], split_filter: SplitFilter, *, log_file: str = "",
               tokens: set[str] | None = None) -> list[Window]:
    """NAVSIM's scene windows of one log, in log order.

    Follows ``filter_scenes``: windows ``frames[i : i + n]`` for ``i = 0, stride, 2 * stride, ...``;
    windows shorter than ``n`` are dropped, so are windows whose current frame has no ``roadblock_ids``
    (when the filter needs a route) and, with ``tokens``, windows whose token is not listed.
    """
    n, h = split_filter.num_frames, split_filter.num_history_frames
    windows = []
    for start in range(0, len(frames), split_filter.stride):
        chunk = list(frames[start:start + n])
        if len(chunk) < n:
            continue
        current = chunk[h - 1]
        if split_filter.has_route and not current["roadblock_ids"]:
            continue
        token = str(current["token"])
        if tokens is not None and token not in tokens:
            continue
        times = [int(f["timestamp"]) for f in chunk]
        gap = max(b - a for a, b in itertools.pairwise(times))
        windows.append(Window(log_file=log_file, start=start, frames=chunk, num_history_frames=h,
                              token=token, max_frame_gap_us=gap))
    return windows


# --------------------------------------------------------------------------------------------------
# frame geometry (float64)
def quaternion_yaw(wxyz: np.ndarray) -> np.ndarray:
    """Yaw of (w, x, y, z) quaternions as NAVSIM takes it: ``pyquaternion.Quaternion(*q).yaw_pitch_roll[0]``.

    pyquaternion's formula is ``atan2(2 (w z - x y), 1 - 2 (y^2 + z^2))`` on the normalised quaternion
    (note the minus sign; it equals the usual z-y-x yaw only when roll and pitch are zero).

    Shapes:
        wxyz [..., 4] -> [...]
    """
    q = np.asarray(wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_matrix(wxyz: Sequence[float]) -> np.ndarray:
    """Rotation matrix ``[3, 3]`` float64 of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = np.asarray(wxyz, dtype=np.float64) / np.linalg.norm(np.asarray(wxyz, dtype=np.float64))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def ego_pose(frame: dict) -> np.ndarray:
    """Global rear-axle pose ``[3]`` float64 (x, y, yaw) of a frame, as NAVSIM's ``EgoStatus.ego_pose``."""
    xy = np.asarray(frame["ego2global_translation"], dtype=np.float64)[:2]
    return np.array([xy[0], xy[1], float(quaternion_yaw(frame["ego2global_rotation"]))])


def to_local(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Global poses in the frame of ``origin`` (NAVSIM's ``convert_absolute_to_relative_se2_array``).

    Shapes:
        origin [3], poses [N, 3] -> [N, 3] (heading wrapped to [-pi, pi))
    """
    c, s = math.cos(origin[2]), math.sin(origin[2])
    d = np.asarray(poses, dtype=np.float64) - origin  # [N, 3]
    heading = principal_value(d[:, 2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], heading], axis=-1)


def to_global(origin: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Poses given in the frame of ``origin`` in the global frame (heading wrapped to [-pi, pi)).

    Shapes:
        origin [3], local [N, 3] -> [N, 3]
    """
    c, s = math.cos(origin[2]), math.sin(origin[2])
    p = np.asarray(local, dtype=np.float64)
    x = origin[0] + c * p[:, 0] - s * p[:, 1]
    y = origin[1] + s * p[:, 0] + c * p[:, 1]
    return np.stack([x, y, principal_value(p[:, 2] + origin[2])], axis=-1)


# --------------------------------------------------------------------------------------------------
# agents and traffic lights at 10 Hz (NAVSIM's metric-cache resampling of the 2 Hz keyframes)
@dataclass
class Tracks:
    """Objects of a scene at the 51 context frames (10 Hz, 0..5 s).

    Shapes:
        tokens [A] str; agent_class int64 [A]; size_m [A, 3] (l, w, h); present bool [A, 51];
        pose [A, 51, 3] (box centre, global); velocity_mps [A, 51, 2] (global; 0 for static objects)

    Example:
        >>> import numpy as np
        >>> t = Tracks(tokens=[], agent_class=np.zeros(0, dtype=np.int64), size_m=np.zeros((0, 3)),
        ...            present=np.zeros((0, 51), dtype=bool), pose=np.zeros((0, 51, 3)),
        ...            velocity_mps=np.zeros((0, 51, 2)))
        >>> t.pose.shape
        (0, 51, 3)
    """

    tokens: list[str]
    agent_class: np.ndarray
    size_m: np.ndarray
    present: np.ndarray
    pose: np.ndarray
    velocity_mps: np.ndarray


def interpolate_tracks(*, boxes: Sequence[np.ndarray], names: Sequence[Sequence[str]],
                       velocities: Sequence[np.ndarray], track_tokens: Sequence[Sequence[str]],
                       ego_poses: np.ndarray) -> Tracks:
    """The 2 Hz boxes of the 11 keyframes (0, 0.5, .., 5 s) as tracks at 10 Hz, as NAVSIM's metric cache.

    Boxes ``(x, y, z, l, w, h, yaw)`` are in each keyframe's ego frame and go to global with that frame's
    ego pose; ``velocity[:2]`` is read in the ego frame (NAVSIM's reading) and rotated to global. Per track
    token, (x, y, unwrapped heading, vx, vy) are interpolated linearly between the keyframes where the track
    is seen, at every 10 Hz frame from its first to its last sighting; a track seen at one keyframe only
    is present, unchanged, at all 51 frames (NAVSIM's quirk). Class and size come from the first sighting;
    objects that are not agents (`schema.AGENT_CLASSES`) get zero velocity.

    Shapes:
        boxes K x [n_k, 7], velocities K x [n_k, 3], names / track_tokens K x [n_k], ego_poses [K, 3]
        (K = 11) -> `Tracks` with A = number of distinct track tokens (order of first sighting)
    """
    num_keys = len(boxes)
    if num_keys != NUM_KEYFRAMES:
        raise ValueError(
            f"interpolate_tracks takes {NUM_KEYFRAMES} keyframes (0..5 s at 2 Hz), got {num_keys}")
    row: dict[str, int] = {}
    first: list[tuple[int, int]] = []
    for k in range(num_keys):
        for i, token in enumerate(track_tokens[k]):
            if token not in row:
                row[token] = len(first)
                first.append((k, i))
    num_tracks = len(first)
    state = np.zeros((num_tracks, num_keys, 5))  # [A, K, (x, y, heading, vx, vy)]
    seen = np.zeros((num_tracks, num_keys), dtype=bool)
    for k in range(num_keys):
        if not len(track_tokens[k]):
            continue
        b = np.asarray(boxes[k], dtype=np.float64).reshape(-1, 7)
        v = np.asarray(velocities[k], dtype=np.float64).reshape(-1, 3)
        rows = np.array([row[t] for t in track_tokens[k]])
        c, s = math.cos(ego_poses[k, 2]), math.sin(ego_poses[k, 2])
        state[rows, k, :3] = to_global(ego_poses[k], b[:, [0, 1, 6]])
        state[rows, k, 3] = c * v[:, 0] - s * v[:, 1]
        state[rows, k, 4] = s * v[:, 0] + c * v[:, 1]
        seen[rows, k] = True
    keys = np.arange(num_keys)
    prev_seen = np.maximum.accumulate(np.where(seen, keys, -1), axis=1)  # [A, K] last sighting <= k, or -1
    next_seen = np.flip(np.minimum.accumulate(np.flip(np.where(seen, keys, num_keys), 1), axis=1), 1)
    first_key = np.array([f[0] for f in first], dtype=np.int64)
    filled = np.where(prev_seen >= 0, prev_seen, first_key[:, None])  # [A, K] a seen keyframe for every k
    state = np.take_along_axis(state, filled[..., None], axis=1)
    state[..., 2] = np.unwrap(state[..., 2], axis=1)  # repeated headings add no turns: same as on sightings

    u = np.arange(schema.NUM_CONTEXT_FRAMES) / KEYFRAME_STEPS  # [51] time in keyframes
    lo = prev_seen[:, np.floor(u).astype(int)]  # [A, 51]
    hi = next_seen[:, np.ceil(u).astype(int)]
    present = (lo >= 0) & (hi < num_keys)
    lo_c, hi_c = np.clip(lo, 0, num_keys - 1), np.clip(hi, 0, num_keys - 1)
    span = (hi_c - lo_c).astype(np.float64)
    w = np.where(span > 0, (u[None] - lo_c) / np.where(span > 0, span, 1.0), 0.0)[..., None]  # [A, 51, 1]
    s_lo = np.take_along_axis(state, lo_c[..., None], axis=1)  # [A, 51, 5]
    s_hi = np.take_along_axis(state, hi_c[..., None], axis=1)
    value = s_lo + w * (s_hi - s_lo)
    single = seen.sum(axis=1) == 1  # [A]
    value[single] = state[single, first_key[single]][:, None, :]
    present[single] = True
    value[..., 2] = principal_value(value[..., 2])

    agent_class = np.array([_agent_class(names[k][i]) for k, i in first], dtype=np.int64)
    size = np.array([np.asarray(boxes[k], dtype=np.float64).reshape(-1, 7)[i, 3:6] for k, i in first])
    moving = np.isin(agent_class, [int(c) for c in schema.AGENT_CLASSES])
    velocity = np.where(moving[:, None, None] & present[..., None], value[..., 3:5], 0.0)
    pose = np.where(present[..., None], value[..., :3], 0.0)
    return Tracks(tokens=list(row), agent_class=agent_class, size_m=size.reshape(num_tracks, 3),
                  present=present, pose=pose, velocity_mps=velocity)


def _agent_class(name: str) -> int:
    key = str(name).upper()
    if key not in schema.AgentClass.__members__:
        raise ValueError(
            f"unknown object class {str(name)!r}: OpenScene names are "
            f"{[c.lower() for c in schema.AgentClass.__members__]}"
        )
    return int(schema.AgentClass[key])


def lights_10hz(traffic_lights: Sequence[Sequence[tuple[int, bool]]],
                lane_connector_polygon_index: dict[str, int]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Traffic lights of the 11 keyframes as ``(polygon index [L], red [L, 51], lane connector ids [L])``.

    A light is a lane connector listed in some keyframe's ``traffic_lights`` whose polygon is in the map
    excerpt (others cannot block anything and are left out); keyframe ``j`` 's status holds for frames
    ``5 j .. 5 j + 4`` (zero-order hold, NAVSIM's ``_interpolate_traffic_light_status``); a connector not
    listed at a keyframe is not red there.
    """
    ids: list[str] = []
    for lights in traffic_lights:
        for lane_connector_id, _ in lights:
            key = str(int(lane_connector_id))
            if key in lane_connector_polygon_index and key not in ids:
                ids.append(key)
    red_keys = np.zeros((len(ids), len(traffic_lights)), dtype=bool)
    where = {key: i for i, key in enumerate(ids)}
    for j, lights in enumerate(traffic_lights):
        for lane_connector_id, is_red in lights:
            i = where.get(str(int(lane_connector_id)))
            if i is not None:
                red_keys[i, j] = bool(is_red)
    frame_key = np.minimum(np.arange(schema.NUM_CONTEXT_FRAMES) // KEYFRAME_STEPS, len(traffic_lights) - 1)
    index = np.array([lane_connector_polygon_index[key] for key in ids], dtype=np.int64)
    return index, red_keys[:, frame_key], ids

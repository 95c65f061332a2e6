"""nuScenes keyframes -> `Scene` s, read through nuscenes-devkit (``NuScenes(version, dataroot)``).

One scene per keyframe (``sample``, 2 Hz) that has 3 keyframes before it and 8 after it in its nuScenes
scene, so that the ego history (t0 - 1.5 s .. t0) and the 8 expert poses (0.5 .. 4.0 s) are all logged;
the first 3 and last 8 keyframes of each nuScenes scene give no scene (29 of a 40-keyframe scene remain).
Keyframes are taken as exactly 0.5 s apart, as ST-P3 and UniAD do (nuScenes keyframes are 2 Hz nominal).

* ego: poses of the ``LIDAR_TOP`` keyframe's ``ego_pose`` (nuScenes' ego frame is the rear axle;
  ``LIDAR_TOP`` is the keyframe's clock). Velocity and acceleration are backward finite differences of
  those poses (a_k from v_k - v_{k-1}, the earliest entries copy the first difference that exists),
  rotated into each pose's body frame; nothing of the future enters them. Steering is not in the tables: 0.
* command: the open-loop planning convention, as VAD's ``vad_nuscenes_converter.py`` derives it: the
  ``LIDAR_TOP`` sensor's position 3 s ahead (the 6th next keyframe) in the lidar frame of t0 (x points
  to the ego's right): ``x >= 2 m`` -> right, ``x <= -2 m`` -> left, else straight.
* camera: ``CAM_FRONT`` keyframe images at t0 - 0.5 s and t0, the future frame at t0 + 0.5 s; resized to
  ``image_hw`` (bilinear), the intrinsics scaled with them (`scale_intrinsics`: pixel centres at
  u + 0.5, as the library's camera model); extrinsics (camera -> rear axle) from ``calibrated_sensor``.
  Depth from `explorevla_rl.convert.depth.DepthSource` when a depth folder is given, else zeros.
* agents: every instance annotated on a keyframe of t0 .. t0 + 5 s; its box (centre, yaw, size reordered
  from nuScenes' (w, l, h) to (l, w, h)) and velocity (``NuScenes.box_velocity``, global, NaN -> 0) at
  the 51 frames of 0.1 s by linear interpolation between consecutive annotated keyframes (yaw on the
  shorter arc); ``agent_present`` is False where the instance is not annotated on both neighbours.
* map: nuScenes has no route and no traffic-light states, and the polygons need the map expansion:
  scenes carry no polygons, no centerline, no lights and no reference trajectory (``Q = C = L = R = 0``).
  They serve the nuScenes open-loop metrics (`explorevla_rl.eval.nuscenes_metrics`); without a drivable
  area and a centerline they cannot be PDM-scored.
* identity: token = sample token, log_name = the nuScenes scene name (one MCAP log per nuScenes scene),
  split from ``nuscenes.utils.splits.create_splits_scenes`` (``train``/``val``, or ``mini_train``/
  ``mini_val`` for v1.0-mini, written as ``train``/``val``), scene_type from the scene description
  (``day``, ``night``, ``rain``, ``night-rain``).

Example:
    >>> import numpy as np
    >>> from explorevla_rl.convert.nuscenes import driving_command, backward_kinematics
    >>> driving_command(lateral_right_m=-3.0).name
    'LEFT'
    >>> poses = np.array([[0.0, 0, 0], [1, 0, 0], [2.5, 0, 0], [4.5, 0, 0]])
    >>> v, a = backward_kinematics(poses, step_s=0.5)
    >>> v[:, 0].tolist(), a[:, 0].tolist()
    ([2.0, 2.0, 3.0, 4.0], [2.0, 2.0, 2.0, 2.0])
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from explorevla_rl import defaults, schema
from explorevla_rl.angles import principal_value
from explorevla_rl.scenes.dataset import DatasetWriter
from explorevla_rl.scenes.scene import Scene

__all__ = [
    "CAMERA",
    "ConversionError",
    "ConversionSummary",
    "NuScenesConverter",
    "agent_class_of",
    "backward_kinematics",
    "convert_nuscenes",
    "driving_command",
    "interpolate_keyframes",
    "scale_intrinsics",
    "scene_type_of",
    "split_scene_names",
    "to_local_frame",
]

CAMERA = "CAM_FRONT"
LIDAR = "LIDAR_TOP"
NUM_PAST = schema.NUM_EGO_HISTORY - 1  # keyframes before t0 in the ego history
NUM_FUTURE = schema.NUM_POSES  # keyframes after t0 in the expert trajectory
KEYFRAME_STEP_S = 0.5
MAX_KEYFRAME_GAP_S = 0.75
FRAMES_PER_KEYFRAME = round(KEYFRAME_STEP_S / schema.CONTEXT_INTERVAL_S)  # 5
NUM_CONTEXT_KEYFRAMES = (schema.NUM_CONTEXT_FRAMES - 1) // FRAMES_PER_KEYFRAME + 1  # 11: t0 .. t0 + 5 s
COMMAND_KEYFRAME = 6  # the command looks 3 s ahead
COMMAND_THRESHOLD_M = 2.0
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
_SPLIT_NAMES = {"v1.0-mini": {"train": "mini_train", "val": "mini_val"},
                "v1.0-trainval": {"train": "train", "val": "val"}}
#: nuScenes category prefixes -> `schema.AgentClass` (first match wins)
_CATEGORY_CLASSES = (
    ("vehicle.bicycle", schema.AgentClass.BICYCLE),
    ("vehicle.motorcycle", schema.AgentClass.BICYCLE),
    ("vehicle.", schema.AgentClass.VEHICLE),
    ("human.pedestrian", schema.AgentClass.PEDESTRIAN),
    ("movable_object.trafficcone", schema.AgentClass.TRAFFIC_CONE),
    ("movable_object.barrier", schema.AgentClass.BARRIER),
)


class ConversionError(ValueError):
    """A nuScenes release that cannot be converted; the message names the file or record and the fix.

    Example:
        >>> import tempfile
        >>> tmp = tempfile.mkdtemp()
        >>> convert_nuscenes(tmp, version="v1.0-test", out_dir=os.path.join(tmp, "out"))  # no annotations
        Traceback (most recent call last):
        ...
        explorevla_rl.convert.nuscenes.ConversionError: version 'v1.0-test' is not one of ['v1.0-mini', ...]
        >>> issubclass(ConversionError, ValueError)
        True
    """


@dataclass(kw_only=True)
class ConversionSummary:
    """What `convert_nuscenes` wrote.

    Example:
        >>> ConversionSummary(scenes_per_split={"train": 3, "val": 1}, num_nuscenes_scenes=2).num_scenes
        4
    """

    scenes_per_split: dict[str, int]
    num_nuscenes_scenes: int
    notes: list[str] = field(default_factory=list)

    @property
    def num_scenes(self) -> int:
        return sum(self.scenes_per_split.values())


# --------------------------------------------------------------------------------------------------
# pure helpers
def driving_command(*, lateral_right_m: float) -> schema.Command:
    """The ST-P3 / UniAD command from the lidar's lateral offset 3 s ahead (positive to the right)."""
    if lateral_right_m >= COMMAND_THRESHOLD_M:
        return schema.Command.RIGHT
    if lateral_right_m <= -COMMAND_THRESHOLD_M:
        return schema.Command.LEFT
    return schema.Command.STRAIGHT


def to_local_frame(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Global poses in the frame of ``origin`` (x forward, y left), heading wrapped to [-pi, pi).

    Shapes:
        poses [N, 3] (x, y, heading), origin [3] -> [N, 3] float64
    """
    c, s = math.cos(origin[2]), math.sin(origin[2])
    d = poses[:, :2] - origin[:2]  # [N, 2]
    heading = principal_value(poses[:, 2] - origin[2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], heading], axis=-1)


def backward_kinematics(poses: np.ndarray, *, step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration in each pose's body frame by backward differences of global poses.

    ``v_k = (p_k - p_{k-1}) / step_s`` and ``a_k = (v_k - v_{k-1}) / step_s``; entries with no earlier
    pose copy the first difference that exists (``v_0 = v_1``, ``a_0 = a_1 = a_2``).

    Shapes:
        poses [N >= 3, 3] (x, y, heading, global) -> velocity_mps [N, 2], acceleration_mps2 [N, 2]
    """
    if poses.shape[0] < 3:
        raise ValueError(f"backward_kinematics needs at least 3 poses, got {poses.shape[0]}")
    v = np.diff(poses[:, :2], axis=0) / step_s  # [N-1, 2] global
    v = np.concatenate([v[:1], v], axis=0)  # [N, 2]
    a = np.diff(v[1:], axis=0) / step_s  # [N-2, 2]
    a = np.concatenate([a[:1], a[:1], a], axis=0)  # [N, 2]
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])

    def body(g: np.ndarray) -> np.ndarray:
        return np.stack([c * g[:, 0] + s * g[:, 1], -s * g[:, 0] + c * g[:, 1]], axis=-1)

    return body(v), body(a)


def interpolate_keyframes(values: np.ndarray, annotated: np.ndarray, *, angle_columns: tuple[int, ...] = ()
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of per-keyframe values onto the 10 Hz context frames.

    Frame k lies at keyframe position ``k / 5``; it is present when both neighbouring keyframes are
    annotated (one keyframe when k falls on it). Columns in ``angle_columns`` interpolate on the
    shorter arc and come out wrapped to [-pi, pi).

    Shapes:
        values [K, D] (NaN where not annotated), annotated bool [K] -> [51, D] (0 where absent), bool [51]

    Example:
        >>> v, ok = interpolate_keyframes(np.array([[0.0], [1.0], [np.nan]] + [[np.nan]] * 8),
        ...                               np.array([True, True] + [False] * 9))
        >>> v[:7, 0].round(2).tolist(), ok[:7].tolist()
        ([0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 0.0], [True, True, True, True, True, True, False])
    """
    num_frames = schema.NUM_CONTEXT_FRAMES
    pos = np.arange(num_frames) / FRAMES_PER_KEYFRAME  # [51] keyframe positions
    lo = np.minimum(np.floor(pos).astype(int), values.shape[0] - 1)
    hi = np.minimum(lo + 1, values.shape[0] - 1)
    w = (pos - lo)[:, None]  # [51, 1]
    exact = w[:, 0] == 0
    present = annotated[lo] & (exact | annotated[hi])
    a, b = values[lo], values[hi]  # [51, D]
    b = np.where(exact[:, None], a, b)
    delta = b - a
    for col in angle_columns:
        delta[:, col] = principal_value(delta[:, col])
    out = a + w * delta
    for col in angle_columns:
        out[:, col] = principal_value(out[:, col])
    return np.where(present[:, None], out, 0.0), present


def scale_intrinsics(intrinsics: np.ndarray, *, original_hw: tuple[int, int], image_hw: tuple[int, int]
                     ) -> np.ndarray:
    """Intrinsics of a resized image, in the library's pixel convention (pixel u's centre at u + 0.5).

    nuScenes (like OpenCV) puts pixel centres at integers, so the principal point first moves by half a
    pixel: ``c' = (c + 0.5) * s``, ``f' = f * s`` with ``s = new size / original size`` per axis.

    Shapes:
        intrinsics [3, 3] -> [3, 3] float64

    Example:
        >>> k = np.array([[20.0, 0, 16], [0, 20, 8], [0, 0, 1]])
        >>> scale_intrinsics(k, original_hw=(16, 32), image_hw=(8, 16)).tolist()
        [[10.0, 0.0, 8.25], [0.0, 10.0, 4.25], [0.0, 0.0, 1.0]]
    """
    sy, sx = image_hw[0] / original_hw[0], image_hw[1] / original_hw[1]
    k = np.asarray(intrinsics, dtype=np.float64)
    out = k.copy()
    out[0] = [k[0, 0] * sx, k[0, 1] * sx, (k[0, 2] + 0.5) * sx]
    out[1] = [k[1, 0] * sy, k[1, 1] * sy, (k[1, 2] + 0.5) * sy]
    return out


def agent_class_of(category_name: str) -> schema.AgentClass:
    """`schema.AgentClass` of a nuScenes category (bicycles and motorcycles are BICYCLE; the rest of
    ``vehicle.*`` VEHICLE; everything without a match, e.g. animals, debris, GENERIC_OBJECT)."""
    for prefix, cls in _CATEGORY_CLASSES:
        if category_name.startswith(prefix):
            return cls
    return schema.AgentClass.GENERIC_OBJECT


def scene_type_of(description: str) -> str:
    """``day``, ``night``, ``rain`` or ``night-rain`` from a nuScenes scene description."""
    text = description.lower()
    kinds = [k for k in ("night", "rain") if k in text]
    return "-".join(kinds) if kinds else "day"


def split_scene_names(version: str) -> dict[str, list[str]]:
    """nuScenes scene names of each output split (``train``, ``val``) from nuscenes-devkit's splits."""
    from nuscenes.utils.splits import create_splits_scenes

    if version not in _SPLIT_NAMES:
        raise ConversionError(
            f"version {version!r} has no train/val split: use one of {sorted(_SPLIT_NAMES)}")
    devkit = create_splits_scenes()
    return {ours: list(devkit[theirs]) for ours, theirs in _SPLIT_NAMES[version].items()}


def _yaw(rotation_wxyz: list[float]) -> float:
    from nuscenes.eval.common.utils import quaternion_yaw
    from pyquaternion import Quaternion

    return float(quaternion_yaw(Quaternion(rotation_wxyz)))


def _pose(record: dict) -> np.ndarray:
    """(x, y, yaw) float64 [3] of an ego_pose or sample_annotation record."""
    return np.array([record["translation"][0], record["translation"][1], _yaw(record["rotation"])])


# --------------------------------------------------------------------------------------------------
class NuScenesConverter:
    """Builds `Scene` s from one loaded nuScenes release.

    Args:
        nusc: a ``nuscenes.nuscenes.NuScenes``.
        image_hw: camera frame size (H, W); ``None`` keeps each image's own size.
        depth_root: a depth-map folder (`explorevla_rl.convert.depth.DepthSource`), or ``None`` for zeros.

    Example:
        >>> import tempfile
        >>> from nuscenes.nuscenes import NuScenes
        >>> from tests.convert.fixtures_nuscenes import write_nuscenes_fixture
        >>> root = write_nuscenes_fixture(tempfile.mkdtemp())
        >>> converter = NuScenesConverter(nusc=NuScenes("v1.0-mini", str(root), verbose=False))
        >>> [len(converter.window_tokens(s)) for s in converter.nusc.scene]
        [2, 1]
        >>> scene = converter.convert(converter.window_tokens(converter.nusc.scene[0])[0], split="train")
        >>> scene.token, scene.log_name, scene.command_text, scene.camera_image.shape
        ('asample03', 'scene-0061', 'go straight', torch.Size([2, 3, 16, 32]))
    """

    def __init__(self, *, nusc, image_hw: tuple[int, int] | None = None,
                 depth_root: str | os.PathLike | None = None) -> None:
        from explorevla_rl.convert.depth import DepthSource

        self.nusc = nusc
        self.image_hw = None if image_hw is None else (int(image_hw[0]), int(image_hw[1]))
        self.depth = DepthSource(depth_root)
        self._images: dict[str, tuple[np.ndarray, np.ndarray, tuple[int, int]]] = {}
        self._keyframes: tuple[str, list[dict]] = ("", [])

    # ----------------------------------------------------------------------------------------------
    def keyframes(self, scene_record: dict) -> list[dict]:
        """The sample records of a nuScenes scene, in time order (the last scene's list is kept)."""
        if self._keyframes[0] != scene_record["token"]:
            out, token = [], scene_record["first_sample_token"]
            while token:
                sample = self.nusc.get("sample", token)
                out.append(sample)
                token = sample["next"]
            self._keyframes = (scene_record["token"], out)
        return self._keyframes[1]

    def window_tokens(self, scene_record: dict) -> list[str]:
        """Sample tokens of the keyframes that become scenes (3 keyframes before, 8 after)."""
        keys = self.keyframes(scene_record)
        return [s["token"] for s in keys[NUM_PAST: len(keys) - NUM_FUTURE]]

    def max_keyframe_gap_s(self, sample_token: str) -> float:
        """The largest time between consecutive keyframes of a window (3 before .. 10 after), seconds."""
        sample = self.nusc.get("sample", sample_token)
        keys = self.keyframes(self.nusc.get("scene", sample["scene_token"]))
        i0 = next(i for i, s in enumerate(keys) if s["token"] == sample_token)
        times_us = [int(s["timestamp"]) for s in keys[max(i0 - NUM_PAST, 0): i0 + NUM_CONTEXT_KEYFRAMES]]
        return max(np.diff(times_us), default=0) * 1e-6

    def convert(self, sample_token: str, *, split: str) -> Scene:
        """The scene of one keyframe (``sample_token`` must be one of `window_tokens`)."""
        nusc = self.nusc
        sample = nusc.get("sample", sample_token)
        scene_record = nusc.get("scene", sample["scene_token"])
        keys = self.keyframes(scene_record)
        i0 = next(i for i, s in enumerate(keys) if s["token"] == sample_token)
        if i0 < NUM_PAST or i0 + NUM_FUTURE >= len(keys):
            raise ConversionError(
                f"sample {sample_token!r} of {scene_record['name']!r} is keyframe {i0} of {len(keys)}: "
                f"a scene needs {NUM_PAST} keyframes before and {NUM_FUTURE} after it (use window_tokens)"
            )
        ego_records = [self._sensor_pose(keys[i], LIDAR) for i in range(i0 - NUM_PAST, i0 + NUM_FUTURE + 1)]
        ego = np.stack([_pose(r) for r in ego_records])  # [4 + 8, 3] global
        history, future = ego[: NUM_PAST + 1], ego[NUM_PAST + 1:]
        velocity, acceleration = backward_kinematics(history, step_s=KEYFRAME_STEP_S)
        command = driving_command(lateral_right_m=self._lidar_lateral_right_m(keys, i0))
        images, depths, intrinsics, extrinsics = self._camera(keys[i0 - 1: i0 + 2], sample_token)
        agents = self._agents(keys[i0: i0 + NUM_CONTEXT_KEYFRAMES])

        scene = Scene.blank(num_agents=len(agents["tokens"]), num_polygons=0, num_centerline=0, num_lights=0,
                            num_reference=0, num_frames=2, num_future=1, image_hw=tuple(images.shape[-2:]),
                            token=sample_token)
        f64 = torch.float64
        scene.log_name = scene_record["name"]
        scene.source = "nuscenes"
        scene.data_split = split
        scene.scene_type = scene_type_of(scene_record["description"])
        scene.command_text = schema.COMMAND_TEXT[command]
        scene.timestamp_us = torch.tensor(int(sample["timestamp"]), dtype=torch.int64)
        scene.ego_time_us = torch.tensor([int(keys[i]["timestamp"]) for i in range(i0 - NUM_PAST, i0 + 1)])
        scene.ego_pose = torch.from_numpy(history).to(f64)
        scene.ego_velocity_mps = torch.from_numpy(velocity).to(f64)
        scene.ego_acceleration_mps2 = torch.from_numpy(acceleration).to(f64)
        scene.command = torch.tensor(int(command))
        scene.camera_image = torch.from_numpy(images[:2])
        scene.future_image = torch.from_numpy(images[2:])
        scene.camera_depth_m = torch.from_numpy(depths[:2])
        scene.future_depth_m = torch.from_numpy(depths[2:])
        scene.camera_intrinsics = torch.from_numpy(intrinsics)
        scene.camera_extrinsics = torch.from_numpy(extrinsics)
        scene.expert_poses = torch.from_numpy(to_local_frame(future, history[-1])).to(f64)
        scene.has_expert = torch.tensor(True)
        scene.agent_class = torch.tensor(agents["class"], dtype=torch.int64)
        scene.agent_size_m = torch.from_numpy(agents["size"]).to(f64)
        scene.agent_present = torch.from_numpy(agents["present"])
        scene.agent_pose = torch.from_numpy(agents["pose"]).to(f64)
        scene.agent_velocity_mps = torch.from_numpy(agents["velocity"]).to(f64)
        scene.agent_tokens = agents["tokens"]
        return scene

    # ----------------------------------------------------------------------------------------------
    def _sensor_record(self, sample: dict, channel: str) -> dict:
        token = sample["data"].get(channel)
        if token is None:
            raise ConversionError(
                f"sample {sample['token']!r} has no {channel} keyframe in sample_data.json (it has "
                f"{sorted(sample['data'])}): the converter needs {CAMERA} and {LIDAR} on every keyframe"
            )
        return self.nusc.get("sample_data", token)

    def _sensor_pose(self, sample: dict, channel: str) -> dict:
        return self.nusc.get("ego_pose", self._sensor_record(sample, channel)["ego_pose_token"])

    def _lidar_lateral_right_m(self, keys: list[dict], i0: int) -> float:
        """x of the lidar 3 s ahead in the lidar frame of t0 (the command's input)."""
        from nuscenes.utils.geometry_utils import transform_matrix
        from pyquaternion import Quaternion

        def global_from_lidar(sample: dict) -> np.ndarray:
            sd = self._sensor_record(sample, LIDAR)
            pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
            cs = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            return (transform_matrix(pose["translation"], Quaternion(pose["rotation"]))
                    @ transform_matrix(cs["translation"], Quaternion(cs["rotation"])))

        ahead = global_from_lidar(keys[i0 + COMMAND_KEYFRAME])[:, 3]  # [4] homogeneous lidar origin, global
        return float((np.linalg.inv(global_from_lidar(keys[i0])) @ ahead)[0])

    def _image(self, sd: dict) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
        """CAM_FRONT frame as uint8 [3, H, W], its depth float32 [H, W] and the file's (h, w), cached."""
        if sd["token"] in self._images:
            return self._images[sd["token"]]
        path = Path(self.nusc.dataroot) / sd["filename"]
        try:
            with Image.open(path) as raw:
                original_hw = (raw.height, raw.width)
                if self.image_hw is not None:
                    raw.draft("RGB", (self.image_hw[1], self.image_hw[0]))  # JPEG DCT scaling, never below
                rgb = raw.convert("RGB")
        except OSError as err:  # FileNotFoundError included
            raise ConversionError(
                f"{path}: cannot read the {CAMERA} image of sample_data {sd['token']!r} ({err}); the release "
                "needs its samples/ folder beside the tables"
            ) from err
        if self.image_hw is not None and rgb.size != (self.image_hw[1], self.image_hw[0]):
            rgb = rgb.resize((self.image_hw[1], self.image_hw[0]), Image.Resampling.BILINEAR)
        image = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8).transpose(2, 0, 1))  # [3, H, W]
        hw = image.shape[1:]
        try:
            depth = self.depth.load(sd["filename"], hw)
        except (FileNotFoundError, ValueError) as err:
            raise ConversionError(str(err)) from err
        depth = np.zeros(hw, dtype=np.float32) if depth is None else depth.astype(np.float32)
        if len(self._images) > 64:  # windows of one scene share frames; keep a few scenes' worth
            self._images.clear()
        self._images[sd["token"]] = (image, depth, original_hw)
        return self._images[sd["token"]]

    def _camera(self, samples: list[dict], token: str
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Images [3, 3, H, W] (t0 - 0.5 s, t0, t0 + 0.5 s), depths [3, H, W], intrinsics, extrinsics."""
        from nuscenes.utils.geometry_utils import transform_matrix
        from pyquaternion import Quaternion

        records = [self._sensor_record(s, CAMERA) for s in samples]
        frames = [self._image(sd) for sd in records]
        images = np.stack([f[0] for f in frames])
        depths = np.stack([f[1] for f in frames])
        current = records[1]
        cs = self.nusc.get("calibrated_sensor", current["calibrated_sensor_token"])
        intrinsics = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
        if intrinsics.shape != (3, 3):
            raise ConversionError(
                f"calibrated_sensor {cs['token']!r} of sample {token!r}: camera_intrinsic has shape "
                f"{intrinsics.shape}, expected 3 x 3"
            )
        h, w = images.shape[-2:]
        intrinsics = scale_intrinsics(intrinsics, original_hw=frames[1][2], image_hw=(h, w))
        extrinsics = transform_matrix(cs["translation"], Quaternion(cs["rotation"]))  # camera -> ego body
        return images, depths, intrinsics.astype(np.float32), extrinsics.astype(np.float32)

    def _agents(self, context: list[dict]) -> dict:
        """Boxes and velocities of every instance annotated on the context keyframes, at 51 frames."""
        nusc, K = self.nusc, NUM_CONTEXT_KEYFRAMES
        by_instance: dict[str, dict[int, dict]] = {}
        for j, sample in enumerate(context):
            for ann_token in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_token)
                by_instance.setdefault(ann["instance_token"], {})[j] = ann
        tokens, classes, sizes, poses, velocities, presents = [], [], [], [], [], []
        for instance, anns in by_instance.items():
            values = np.full((K, 5), np.nan)  # x, y, yaw, vx, vy per keyframe
            annotated = np.zeros(K, dtype=bool)
            for j, ann in anns.items():
                vel = nusc.box_velocity(ann["token"])[:2]
                values[j] = [*_pose(ann), *np.nan_to_num(vel, nan=0.0)]
                annotated[j] = True
            track, present = interpolate_keyframes(values, annotated, angle_columns=(2,))
            if not present.any():
                continue
            first = anns[min(anns)]
            width, length, height = first["size"]
            tokens.append(instance)
            classes.append(int(agent_class_of(first["category_name"])))
            sizes.append([length, width, height])
            poses.append(track[:, :3])
            velocities.append(track[:, 3:])
            presents.append(present)
        T = schema.NUM_CONTEXT_FRAMES
        return {
            "tokens": tokens,
            "class": classes,
            "size": np.asarray(sizes, dtype=np.float64).reshape(-1, 3),
            "pose": np.asarray(poses, dtype=np.float64).reshape(-1, T, 3),
            "velocity": np.asarray(velocities, dtype=np.float64).reshape(-1, T, 2),
            "present": np.asarray(presents, dtype=bool).reshape(-1, T),
        }


# --------------------------------------------------------------------------------------------------
def _open(dataroot: Path, version: str):
    from nuscenes.nuscenes import NuScenes

    table_root = dataroot / version
    if not table_root.is_dir():
        raise ConversionError(
            f"{table_root} does not exist: --dataroot must hold the {version}/ folder of JSON tables "
            f"(download and unpack the nuScenes release there)"
        )
    missing = [t for t in TABLES if not (table_root / f"{t}.json").is_file()]
    if missing:
        raise ConversionError(f"{table_root} lacks the tables {', '.join(f'{t}.json' for t in missing)}; "
                              "nuscenes-devkit loads all 13 tables")
    try:
        return NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (AssertionError, KeyError, ValueError) as err:  # the devkit checks with assert
        raise ConversionError(
            f"nuscenes-devkit cannot load {table_root}: {type(err).__name__}: {err}") from err


def convert_nuscenes(dataroot: str | os.PathLike, *, version: str, out_dir: str | os.PathLike,
                     depth_root: str | os.PathLike | None = None,
                     image_hw: tuple[int, int] | None = defaults.IMAGE_HW_SMALL,
                     max_scenes: int | None = None, splits: list[str] | None = None,
                     max_keyframe_gap_s: float = MAX_KEYFRAME_GAP_S, progress: bool = False
                     ) -> ConversionSummary:
    """Convert the train/val keyframes of a nuScenes release into a scene dataset under ``out_dir``.

    Args:
        image_hw: camera frame size (default the CPU-scale ``defaults.IMAGE_HW_SMALL``; the paper's is
            ``defaults.IMAGE_HW_REAL``); ``None`` keeps the files' size (900 x 1600).
        max_scenes: keep the first N nuScenes scenes of each split (in table order).
        splits: output splits (default both, ``train`` and ``val``).
        max_keyframe_gap_s: drop a keyframe whose window (3 before .. 10 after) has two consecutive
            keyframes further apart than this (nuScenes keyframes are 0.5 s apart, give or take 0.05 s).
        progress: a tqdm bar over the nuScenes scenes.

    Scenes are written log by log (one nuScenes scene is one log) with `DatasetWriter`, so memory holds
    one nuScenes scene's keyframes at a time (about 0.15 MB a keyframe at 64 x 112, 2.4 MB at 256 x 448).

    Raises:
        ConversionError: a missing folder, table or image, an unknown split, or no scene at all.
    """


    if version not in _SPLIT_NAMES:
        raise ConversionError(f"version {version!r} is not one of {sorted(_SPLIT_NAMES)}")
    wanted = split_scene_names(version)
    splits = list(wanted) if splits is None else list(splits)
    unknown = [s for s in splits if s not in wanted]
    if unknown:
        raise ConversionError(f"unknown split(s) {unknown}: nuScenes gives {sorted(wanted)}")
    nusc = _open(Path(dataroot), version)
    converter = NuScenesConverter(nusc=nusc, image_hw=image_hw, depth_root=depth_root)
    split_of = {name: split for split in splits for name in wanted[split]}
    writer = DatasetWriter(out_dir)
    written = dict.fromkeys(splits, 0)
    taken = dict.fromkeys(splits, 0)
    notes: list[str] = []
    outside, short, gaps = 0, 0, 0
    for record in tqdm(nusc.scene, desc="nuscenes scenes", unit="scene", disable=not progress):
        split = split_of.get(record["name"])
        if split is None:
            outside += 1
            continue
        if max_scenes is not None and taken[split] >= max_scenes:
            continue
        taken[split] += 1
        tokens = converter.window_tokens(record)
        short += not tokens
        log: list[Scene] = []
        for token in tokens:
            if converter.max_keyframe_gap_s(token) > max_keyframe_gap_s:
                gaps += 1
                continue
            log.append(converter.convert(token, split=split))
        writer.write_log(log, split=split)
        written[split] += len(log)
    if not any(written.values()):
        raise ConversionError(
            f"no scene of {Path(dataroot) / version} gave a keyframe with {NUM_PAST} keyframes before and "
            f"{NUM_FUTURE} after it in the splits {splits}"
        )
    if gaps:
        notes.append(f"{gaps} keyframes were dropped: their window has keyframes more than "
                     f"{max_keyframe_gap_s} s apart")
    if outside:
        notes.append(f"{outside} nuScenes scenes are in none of the splits {splits} and were skipped")
    if short:
        notes.append(f"{short} nuScenes scenes have fewer than {NUM_PAST + NUM_FUTURE + 1} keyframes "
                     "and gave no scene")
    notes.append("no map expansion polygons, route, traffic lights or PDM-Closed reference: the scenes "
                 "are for the nuScenes L2 / collision metrics (explorevla-rl eval --metric nuscenes)")
    writer.close()
    return ConversionSummary(scenes_per_split={s: n for s, n in written.items() if n},
                             num_nuscenes_scenes=sum(taken.values()), notes=notes)

"""NAVSIM/OpenScene windows -> `Scene` s, and the ``convert navsim`` driver.

One NAVSIM scene (a `Window` of 4 history + 10 future frames at 2 Hz, token of frame 3) becomes one
`Scene`:

* ego: the 4 history poses (float64 global rear axle, yaw from the quaternion as NAVSIM takes it), their
  body-frame velocity and acceleration (``ego_dynamic_state``), the command from the current frame's
  one-hot ``driving_command``;
* camera: CAM_F0 of the previous and current frame (and the +0.5 s frame as ``future_image``) resized to
  the chosen size, intrinsics scaled to it, extrinsics camera -> rear axle (``lidar2ego @ sensor2lidar``),
  depth from a `DepthSource` (zeros without one);
* expert: frames 4..11 in the rear-axle frame of frame 3 (NAVSIM's ``Scene.get_future_trajectory(8)``);
* agents: the 2 Hz boxes of frames 3..13 (ego frame -> global with each frame's ego pose; velocities
  ``gt_velocity_3d[:2]`` read in the ego frame as NAVSIM does, rotated to global) interpolated to 10 Hz per
  track token as NAVSIM's metric cache does (`openscene.interpolate_tracks`);
* map, route, centerline and speed limit from the nuPlan map (``NuPlanMap.scene_map``), traffic lights red
  per 10 Hz frame by zero-order hold of the 2 Hz ``traffic_lights`` (`openscene.lights_10hz`);
* reference: PDM-Closed's plan (``with_pdm_closed_reference``) or the human trajectory.

Example:
    >>> from explorevla_rl.convert.navsim import ConvertOptions, map_name
    >>> ConvertOptions(split="navmini", reference="human").image_hw, map_name("las_vegas")
    ((64, 112), 'us-nv-las-vegas-strip')
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
from collections import OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from explorevla_rl import defaults, schema
from explorevla_rl.convert.depth import DepthSource
from explorevla_rl.convert.openscene import (
    NUM_KEYFRAMES,
    SPLIT_FILTERS,
    OpenSceneFormatError,
    Tracks,
    Window,
    ego_pose,
    interpolate_tracks,
    lights_10hz,
    load_log,
    log_files,
    quaternion_matrix,
    to_local,
    window_log,
)
from explorevla_rl.planning import with_pdm_closed_reference
from explorevla_rl.scenes.dataset import DatasetWriter
from explorevla_rl.scenes.scene import Scene, stack_scenes

__all__ = [
    "CAMERA",
    "ConvertOptions",
    "ConvertSummary",
    "camera_calibration",
    "convert_navsim",
    "expert_poses",
    "map_name",
    "window_to_scene",
]

CAMERA = "CAM_F0"
SIDECAR_FILE = "navsim_scenes.json"
#: OpenScene ``map_location`` values NAVSIM renames to nuPlan map names
MAP_NAMES = {"las_vegas": "us-nv-las-vegas-strip"}
VELOCITY_FRAMES = ("ego", "lidar")
MAP_RADIUS_M = 100.0  # NAVSIM's metric-cache map radius
_FRAME_CACHE_SIZE = 8  # decoded camera frames kept per log (a window uses 3 consecutive ones)
_F64 = torch.float64


def map_name(map_location: str) -> str:
    """The nuPlan map name of an OpenScene ``map_location`` (``las_vegas`` -> ``us-nv-las-vegas-strip``)."""
    return MAP_NAMES.get(map_location, map_location)


@dataclass(frozen=True)
class ConvertOptions:
    """What ``convert navsim`` writes.

    Attributes:
        split: the NAVSIM split (`SPLIT_FILTERS` key): windowing stride and route filter.
        image_hw: camera frames are resized to this size (default the synthetic world's CPU scale).
        reference: ``"pdm-closed"`` (PDM-Closed's plan, as NAVSIM's metric cache) or ``"human"``.
        max_scenes: stop after this many scenes (``None``: all).
        depth_root: folder of depth maps (`DepthSource`); ``None`` writes zero depth.
        max_frame_gap_us: drop windows whose largest frame step exceeds this (``None`` keeps NAVSIM's
            windows, gaps and all; every window's gap is in the sidecar either way).
        tokens: keep only these scene tokens (NAVSIM's explicit token lists), ``None`` keeps all.
        velocity_frame: how ``gt_velocity_3d`` is read: ``"ego"`` (NAVSIM's reading: its x, y are taken as
            ego-frame, default, for parity) or ``"lidar"`` (the producer's actual frame: rotated by
            ``lidar2ego`` into the ego frame first).

    Example:
        >>> ConvertOptions(split="navtest", image_hw=(256, 448)).reference
        'pdm-closed'
        >>> ConvertOptions(split="navhard")
        Traceback (most recent call last):
        ...
        ValueError: split 'navhard' is not one of [...]
    """

    split: str = "navtrain"
    image_hw: tuple[int, int] = defaults.IMAGE_HW_SMALL
    reference: str = "pdm-closed"
    max_scenes: int | None = None
    depth_root: str | os.PathLike | None = None
    max_frame_gap_us: int | None = None
    tokens: frozenset[str] | None = None
    velocity_frame: str = "ego"

    def __post_init__(self) -> None:
        if self.split not in SPLIT_FILTERS:
            raise ValueError(f"split {self.split!r} is not one of {sorted(SPLIT_FILTERS)}")
        if self.reference not in ("pdm-closed", "human"):
            raise ValueError(f"reference must be 'pdm-closed' or 'human', got {self.reference!r}")
        if self.velocity_frame not in VELOCITY_FRAMES:
            raise ValueError(f"velocity_frame must be one of {VELOCITY_FRAMES}, got {self.velocity_frame!r}")
        if len(self.image_hw) != 2 or min(self.image_hw) < 1:
            raise ValueError(f"image_hw must be two positive sizes (H, W), got {self.image_hw}")


@dataclass
class ConvertSummary:
    """Counts of one conversion.

    Example:
        >>> summary = ConvertSummary(out_dir=Path("out"), split_name="navmini", num_logs=1, num_scenes=2)
        >>> summary.describe().split(":")[0]
        "wrote 2 scenes (split 'navmini') from 1 logs to out"
    """

    out_dir: Path
    split_name: str
    num_logs: int = 0
    num_windows: int = 0
    num_scenes: int = 0
    num_gap_windows: int = 0
    num_dropped_for_gap: int = 0
    per_log: dict[str, int] = field(default_factory=dict)

    def describe(self) -> str:
        return (
            f"wrote {self.num_scenes} scenes (split {self.split_name!r}) from {self.num_logs} logs to "
            f"{self.out_dir}: {self.num_windows} NAVSIM windows, {self.num_gap_windows} of them spanning a "
            f"dropped frame ({self.num_dropped_for_gap} dropped by --max-frame-gap)"
        )


# --------------------------------------------------------------------------------------------------
# ego and expert
def expert_poses(window: Window, *, num_poses: int = schema.NUM_POSES) -> np.ndarray:
    """The future trajectory of NAVSIM's ``Scene.get_future_trajectory(num_poses)`` ``[P, 3]`` float64:
    frames ``h .. h+P-1`` in the rear-axle frame of the current frame ``h-1``."""
    h = window.num_history_frames
    origin = ego_pose(window.current)
    future = np.stack([ego_pose(f) for f in window.frames[h:h + num_poses]])  # [P, 3]
    return to_local(origin, future)


def _command(window: Window) -> int:
    one_hot = np.asarray(window.current["driving_command"]).reshape(-1)
    if one_hot.shape != (len(schema.Command),):
        raise OpenSceneFormatError(
            window.log_file, f"must be a one-hot of {len(schema.Command)} (left, straight, right, unknown), "
            f"got shape {one_hot.shape}", frame=window.start + window.num_history_frames - 1,
            key="driving_command")
    return int(np.argmax(one_hot)) if one_hot.any() else int(schema.Command.UNKNOWN)


# --------------------------------------------------------------------------------------------------
# camera
def camera_calibration(frame: dict, original_hw: tuple[int, int], image_hw: tuple[int, int],
                       *, camera: str = CAMERA) -> tuple[np.ndarray, np.ndarray]:
    """Intrinsics for the resized image and the camera -> rear-axle transform.

    The pickle's ``cam_intrinsic`` puts pixel centres at integers (OpenCV); the library's camera model puts
    pixel ``u`` 's centre at ``u + 0.5`` (as the synthetic renderer), so the principal point moves by half a
    pixel before scaling: ``c' = (c + 0.5) * s``, ``f' = f * s`` with ``s = new size / original size``.

    Returns:
        intrinsics [3, 3] float64, extrinsics [4, 4] float64 (camera optical frame -> rear axle:
        ``lidar2ego @ sensor2lidar``).
    """
    cam = frame["cams"][camera]
    k = np.asarray(cam["cam_intrinsic"], dtype=np.float64).reshape(3, 3)
    sy, sx = image_hw[0] / original_hw[0], image_hw[1] / original_hw[1]
    scaled = k.copy()
    scaled[0, :] = [k[0, 0] * sx, k[0, 1] * sx, (k[0, 2] + 0.5) * sx]
    scaled[1, :] = [0.0, k[1, 1] * sy, (k[1, 2] + 0.5) * sy]
    cam_to_lidar = np.eye(4)
    cam_to_lidar[:3, :3] = np.asarray(cam["sensor2lidar_rotation"], dtype=np.float64).reshape(3, 3)
    cam_to_lidar[:3, 3] = np.asarray(cam["sensor2lidar_translation"], dtype=np.float64).reshape(3)
    lidar_to_ego = np.eye(4)
    lidar_to_ego[:3, :3] = quaternion_matrix(frame["lidar2ego_rotation"])
    lidar_to_ego[:3, 3] = np.asarray(frame["lidar2ego_translation"], dtype=np.float64).reshape(3)
    return scaled, lidar_to_ego @ cam_to_lidar


def _camera_frame(sensors_dir: Path, window: Window, index: int, image_hw: tuple[int, int],
                  depth: DepthSource, cache: OrderedDict | None):
    """``(image uint8 [3, H, W], depth float32 [H, W], original (h, w))`` of the window's frame ``index``,
    from ``cache`` (keyed by image path, holding the last `_FRAME_CACHE_SIZE` frames) when it is there."""
    key = window.frames[index]["cams"][CAMERA]["data_path"]
    if cache is not None and key in cache:
        cache.move_to_end(key)
        return cache[key]
    image, original_hw, rel = _load_image(sensors_dir, window, index, image_hw)
    d = depth.load(rel, image_hw)
    out = (image, torch.zeros(image_hw) if d is None else torch.from_numpy(d), original_hw)
    if cache is not None:
        cache[key] = out
        while len(cache) > _FRAME_CACHE_SIZE:
            cache.popitem(last=False)
    return out


def _load_image(sensors_dir: Path, window: Window, index: int, image_hw: tuple[int, int]):
    """``(uint8 [3, H, W], original (h, w), relative path)`` of the window's frame ``index`` camera."""
    rel = window.frames[index]["cams"][CAMERA]["data_path"]
    path = sensors_dir / rel
    where = dict(frame=window.start + index, key=f"cams.{CAMERA}.data_path")
    if not path.is_file():
        raise OpenSceneFormatError(
            window.log_file, f"names {rel!r}, which is not a file under --sensors {sensors_dir}: pass the "
            "sensor_blobs/<split> folder of this log's split", **where)
    try:
        with Image.open(path) as image:
            original_hw = (image.height, image.width)
            image.draft("RGB", (image_hw[1], image_hw[0]))  # JPEG DCT scaling, never below the target size
            rgb = image.convert("RGB").resize((image_hw[1], image_hw[0]), Image.Resampling.BILINEAR)
    except OSError as err:
        raise OpenSceneFormatError(path, f"is not a readable image ({err})", **where) from err
    return torch.from_numpy(np.asarray(rgb).copy()).permute(2, 0, 1), original_hw, rel  # [3, H, W]


# --------------------------------------------------------------------------------------------------
# agents at 10 Hz
def _velocities(frame: dict, velocity_frame: str) -> np.ndarray:
    """``gt_velocity_3d`` ``[n, 3]`` in the ego frame under the chosen reading."""
    v = np.asarray(frame["anns"]["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3)
    if velocity_frame == "lidar":
        v = v @ quaternion_matrix(frame["lidar2ego_rotation"]).T  # [n, 3] lidar -> ego
    return v


def _window_tracks(window: Window, velocity_frame: str) -> Tracks:
    h = window.num_history_frames
    keyframes = window.frames[h - 1:h - 1 + NUM_KEYFRAMES]
    if len(keyframes) != NUM_KEYFRAMES:
        raise ValueError(
            f"{window.log_file}: scene {window.token} has {len(keyframes)} frames from the current one on, "
            f"the 10 Hz agents need {NUM_KEYFRAMES} (0..5 s): convert with 10 future frames"
        )
    known = {c.lower() for c in schema.AgentClass.__members__}
    for j, f in enumerate(keyframes):
        unknown = sorted({str(n) for n in f["anns"]["gt_names"]} - known)
        if unknown:
            raise OpenSceneFormatError(
                window.log_file, f"holds unknown object classes {unknown}; OpenScene's are {sorted(known)}",
                frame=window.start + h - 1 + j, key="anns.gt_names")
    try:
        return interpolate_tracks(
            boxes=[f["anns"]["gt_boxes"] for f in keyframes],
            names=[f["anns"]["gt_names"] for f in keyframes],
            velocities=[_velocities(f, velocity_frame) for f in keyframes],
            track_tokens=[list(f["anns"]["track_tokens"]) for f in keyframes],
            ego_poses=np.stack([ego_pose(f) for f in keyframes]))
    except ValueError as err:
        raise OpenSceneFormatError(window.log_file, f"{err} (scene {window.token})", key="anns") from err


# --------------------------------------------------------------------------------------------------
# one window -> one Scene
def window_to_scene(window: Window, *, sensors_dir: str | os.PathLike, scene_map, image_hw: tuple[int, int],
                    depth: DepthSource, data_split: str = "", velocity_frame: str = "ego",
                    frame_cache: OrderedDict | None = None) -> Scene:
    """The `Scene` of one NAVSIM window (reference = the human trajectory; see `convert_navsim`).

    ``scene_map`` is the window's map excerpt (``NuPlanMap.scene_map`` around the current pose): polygons,
    layers, tokens, on-route flags, centerline and lane connector -> polygon index. ``frame_cache`` (an
    empty ``OrderedDict`` shared by the windows of one log) keeps the last decoded camera frames, so that
    overlapping windows decode each image once.
    """
    sensors_dir = Path(sensors_dir)
    h = window.num_history_frames
    current = window.current
    history = window.frames[:h]
    poses = np.stack([ego_pose(f) for f in history])  # [4, 3]
    dynamic = np.stack([np.asarray(f["ego_dynamic_state"], dtype=np.float64).reshape(4) for f in history])
    tracks = _window_tracks(window, velocity_frame)
    expert = expert_poses(window)
    command = _command(window)

    past = [h - 1 - k for k in range(defaults.NUM_PAST_FRAMES, -1, -1)]  # previous .. current
    future = [h - 1 + k for k in range(1, defaults.NUM_FUTURE_FRAMES + 1)]
    images, depths, original_hw = [], [], None
    for index in past + future:
        image, d, original_hw = _camera_frame(sensors_dir, window, index, image_hw, depth, frame_cache)
        images.append(image)
        depths.append(d)
    intrinsics, extrinsics = camera_calibration(current, original_hw, image_hw)

    polygons = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in scene_map.polygon_xy]
    traffic = [window.frames[h - 1 + j]["traffic_lights"] for j in range(NUM_KEYFRAMES)]
    light_index, light_red, _ = lights_10hz(traffic, scene_map.lane_connector_polygon_index)
    centerline = np.asarray(scene_map.centerline, dtype=np.float64).reshape(-1, 3)

    scene = Scene.blank(
        num_agents=len(tracks.tokens), num_polygons=len(polygons),
        num_vertices=max((len(p) for p in polygons), default=3), num_centerline=len(centerline),
        num_lights=len(light_index), num_reference=schema.NUM_POSES, num_frames=len(past),
        num_future=len(future), image_hw=image_hw, token=window.token,
    )
    scene.log_name = str(current["log_name"])
    scene.source = "navsim"
    scene.data_split = data_split
    scene.command_text = schema.COMMAND_TEXT[schema.Command(command)]
    scene.timestamp_us = torch.tensor(int(current["timestamp"]), dtype=torch.int64)
    scene.ego_time_us = torch.tensor([int(f["timestamp"]) for f in history], dtype=torch.int64)
    scene.ego_pose = torch.from_numpy(poses)
    scene.ego_velocity_mps = torch.from_numpy(dynamic[:, :2].copy())
    scene.ego_acceleration_mps2 = torch.from_numpy(dynamic[:, 2:].copy())
    scene.command = torch.tensor(command, dtype=torch.int64)

    scene.camera_image = torch.stack(images[:len(past)])
    scene.camera_depth_m = torch.stack(depths[:len(past)]).float()
    scene.future_image = torch.stack(images[len(past):])
    scene.future_depth_m = torch.stack(depths[len(past):]).float()
    scene.camera_intrinsics = torch.from_numpy(intrinsics).float()
    scene.camera_extrinsics = torch.from_numpy(extrinsics).float()

    scene.expert_poses = torch.from_numpy(expert)
    scene.has_expert = torch.tensor(True)

    scene.agent_class = torch.from_numpy(tracks.agent_class)
    scene.agent_size_m = torch.from_numpy(tracks.size_m)
    scene.agent_present = torch.from_numpy(tracks.present)
    scene.agent_pose = torch.from_numpy(tracks.pose)
    scene.agent_velocity_mps = torch.from_numpy(tracks.velocity_mps)
    scene.agent_tokens = list(tracks.tokens)

    for q, ring in enumerate(polygons):  # open rings padded with their last vertex
        scene.polygon_xy[q, :len(ring)] = torch.from_numpy(ring)
        scene.polygon_xy[q, len(ring):] = torch.from_numpy(ring[-1])
    scene.polygon_num_vertices = torch.tensor([len(p) for p in polygons], dtype=torch.int64)
    scene.polygon_layer = torch.tensor([int(x) for x in scene_map.polygon_layer], dtype=torch.int64)
    scene.polygon_on_route = torch.tensor([bool(x) for x in scene_map.polygon_on_route], dtype=torch.bool)
    scene.polygon_tokens = [str(t) for t in scene_map.polygon_tokens]
    scene.centerline = torch.from_numpy(centerline.copy())

    scene.light_polygon_index = torch.from_numpy(light_index)
    scene.light_red = torch.from_numpy(light_red)

    scene.reference_poses = torch.from_numpy(expert.copy())
    scene.reference_interval_s = torch.tensor(schema.POSE_INTERVAL_S, dtype=_F64)
    scene.validate()
    return scene


def _with_pdm_closed(scenes: list[Scene], speed_limits: list[float | None], *,
                     batch_size: int = 64) -> list[Scene]:
    """``scenes`` with PDM-Closed's plan as the reference, planned ``batch_size`` scenes at a time (each
    scene keeps its own sizes; a missing speed limit is NaN: the planner's fallback)."""

    out = []
    for start in range(0, len(scenes), batch_size):
        chunk = scenes[start:start + batch_size]
        limits = torch.tensor([math.nan if v is None else float(v)
                               for v in speed_limits[start:start + batch_size]], dtype=_F64)
        planned = with_pdm_closed_reference(stack_scenes(chunk), speed_limit_mps=limits)
        for i, scene in enumerate(chunk):
            scene = scene.clone(recurse=False)
            scene.reference_poses = planned.reference_poses[i].clone()
            scene.reference_interval_s = planned.reference_interval_s[i].clone()
            scene.reference_valid = planned.reference_valid[i].clone()
            out.append(scene)
    return out


# --------------------------------------------------------------------------------------------------
# the driver
def _open_nuplan_map(maps_root: str | os.PathLike, name: str):
    from explorevla_rl.convert.nuplan_map import NuPlanMap

    return NuPlanMap.open(maps_root, name)


def _excerpt(maps: dict, window: Window, *, open_map: Callable, maps_root: str | os.PathLike):
    """``(map excerpt, map name)`` around the window's current pose (maps opened once per name)."""
    current = window.current
    name = map_name(str(current["map_location"]))
    if name not in maps:
        maps[name] = open_map(maps_root, name)
    try:
        excerpt = maps[name].scene_map(ego_pose=ego_pose(current),
                                       route_roadblock_ids=[str(r) for r in current["roadblock_ids"]],
                                       radius_m=MAP_RADIUS_M)
    except ValueError as err:
        frame = window.start + window.num_history_frames - 1
        raise ValueError(f"{window.log_file}, frame {frame} (scene {window.token}, map {name!r}): the map "
                         f"excerpt failed: {err}") from err
    return excerpt, name


def _sidecar_entry(window: Window, excerpt, *, map_name: str, reference: str) -> dict:
    """What ``navsim_scenes.json`` records for one scene (JSON types only)."""
    current = window.current
    limit = getattr(excerpt, "speed_limit_mps", None)
    return {
        "log_name": str(current["log_name"]), "log_file": Path(window.log_file).name,
        "scene_token": str(current["scene_token"]), "frame_tokens": [str(f["token"]) for f in window.frames],
        "max_frame_gap_us": int(window.max_frame_gap_us), "map_name": map_name,
        "route_roadblock_ids": [str(r) for r in current["roadblock_ids"]],
        "corrected_route_roadblock_ids": [str(r) for r in getattr(excerpt, "route_roadblock_ids", [])],
        "logged_route_lane_ids": [str(r) for r in getattr(excerpt, "logged_route_lane_ids", [])],
        "starting_lane_id": getattr(excerpt, "starting_lane_id", None),
        "speed_limit_mps": None if limit is None else float(limit), "reference": reference,
    }


@dataclass
class _LogResult:
    """The scenes of one log and what the summary and sidecar need of them."""

    scenes: list[Scene] = field(default_factory=list)
    speed_limits: list[float | None] = field(default_factory=list)
    sidecar: dict[str, dict] = field(default_factory=dict)
    num_windows: int = 0
    num_gap_windows: int = 0
    num_dropped_for_gap: int = 0


def _convert_log(path: Path, *, options: ConvertOptions, sensors_dir: Path, maps_root: str | os.PathLike,
                 open_map: Callable, max_scenes: int | None) -> _LogResult:
    """Windows -> scenes (human reference) for one log pickle, at most ``max_scenes`` of them."""
    depth = DepthSource(options.depth_root)
    windows = window_log(load_log(path), SPLIT_FILTERS[options.split], log_file=str(path),
                         tokens=options.tokens)
    out = _LogResult(num_windows=len(windows))
    maps: dict[str, object] = {}  # opened once per log (NuPlanMap.open caches the file per process)
    frames: OrderedDict = OrderedDict()  # decoded camera frames shared by overlapping windows
    for window in windows:
        if max_scenes is not None and len(out.scenes) >= max_scenes:
            break
        out.num_gap_windows += int(window.max_frame_gap_us > round(schema.POSE_INTERVAL_S * 1.5e6))
        if options.max_frame_gap_us is not None and window.max_frame_gap_us > options.max_frame_gap_us:
            out.num_dropped_for_gap += 1
            continue
        excerpt, name = _excerpt(maps, window, open_map=open_map, maps_root=maps_root)
        out.scenes.append(window_to_scene(window, sensors_dir=sensors_dir, scene_map=excerpt,
                                          image_hw=tuple(options.image_hw), depth=depth,
                                          velocity_frame=options.velocity_frame, frame_cache=frames))
        out.speed_limits.append(getattr(excerpt, "speed_limit_mps", None))
        out.sidecar[window.token] = _sidecar_entry(window, excerpt, map_name=name,
                                                   reference=options.reference)
    return out


def _log_results(files: list[Path], *, workers: int, max_scenes: int | None, progress: bool, **kwargs):
    """`_LogResult` of each log in order: in this process, or ``workers`` spawned processes (one log each)."""

    bar = tqdm(total=len(files), desc="navsim logs", unit="log", disable=not progress)
    if workers <= 1:
        total = 0
        for path in files:
            if max_scenes is not None and total >= max_scenes:
                break
            result = _convert_log(path, max_scenes=None if max_scenes is None else max_scenes - total,
                                  **kwargs)
            total += len(result.scenes)
            bar.update()
            yield result
        bar.close()
        return

    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        # at most 2 logs per worker in flight, so finished logs do not pile up in memory
        pending = deque(pool.submit(_convert_log, path, max_scenes=max_scenes, **kwargs)
                        for path in files[:2 * workers])
        for path in files[2 * workers:] + [None] * len(pending):
            result = pending.popleft().result()
            if path is not None:
                pending.append(pool.submit(_convert_log, path, max_scenes=max_scenes, **kwargs))
            yield result
            bar.update()
    bar.close()


def convert_navsim(*, logs_dir: str | os.PathLike, sensors_dir: str | os.PathLike,
                   maps_root: str | os.PathLike, out_dir: str | os.PathLike,
                   options: ConvertOptions = ConvertOptions(), split_name: str | None = None,
                   open_map: Callable | None = None, workers: int = 1,
                   progress: bool = True) -> ConvertSummary:
    """Convert every log of ``logs_dir`` into a scene dataset at ``out_dir``; returns the counts.

    Windows follow NAVSIM's scene filter of ``options.split``; each becomes a `Scene` (`window_to_scene`)
    whose reference is PDM-Closed's plan or the human trajectory. Besides ``index.json`` and ``logs/``, the
    dataset gets ``navsim_scenes.json``: per token the log, nuPlan scene token, the 14 frame tokens, the
    largest frame gap (µs), map name, logged and corrected route roadblock ids, starting lane and speed limit.

    ``open_map(maps_root, map_name)`` returns an object with ``scene_map(ego_pose=, route_roadblock_ids=,
    radius_m=)`` (default ``NuPlanMap.open``). ``workers > 1`` converts that many logs at once in spawned
    processes (``open_map`` must then be a module-level function); the result is the same scenes in the
    same order (with ``max_scenes``, every log is converted and the first scenes are kept).

    Raises:
        OpenSceneFormatError: a pickle or a sensor file it names is missing or malformed (file, frame, key).
        FileNotFoundError: a folder does not exist.
        ValueError: no window of any log passes the split's filter, or a map excerpt fails (the message
            names log, frame, scene and map).
    """
    split_name = split_name or options.split
    sensors_dir = Path(sensors_dir)
    if not sensors_dir.is_dir():
        raise FileNotFoundError(f"sensor folder {sensors_dir} does not exist: pass sensor_blobs/<split>")
    DepthSource(options.depth_root)  # a missing depth folder fails here, before any work
    summary = ConvertSummary(out_dir=Path(out_dir), split_name=split_name)
    writer = DatasetWriter(out_dir)  # log by log: one log's scenes in memory at a time
    sidecar: dict[str, dict] = {}
    files = log_files(logs_dir)
    results = _log_results(files, workers=workers, max_scenes=options.max_scenes, progress=progress,
                           options=options, sensors_dir=sensors_dir, maps_root=maps_root,
                           open_map=open_map or _open_nuplan_map)
    for result in results:
        room = None if options.max_scenes is None else options.max_scenes - summary.num_scenes
        if room is not None and room <= 0:
            continue
        summary.num_logs += 1
        summary.num_windows += result.num_windows
        summary.num_gap_windows += result.num_gap_windows
        summary.num_dropped_for_gap += result.num_dropped_for_gap
        kept = result.scenes[:room]
        if not kept:
            continue
        if options.reference == "pdm-closed":
            kept = _with_pdm_closed(kept, result.speed_limits[:len(kept)])
        writer.write_log(kept, split=split_name)
        summary.num_scenes += len(kept)
        for scene in kept:
            sidecar[scene.token] = result.sidecar[scene.token]
            summary.per_log[scene.log_name] = summary.per_log.get(scene.log_name, 0) + 1
    if not summary.num_scenes:
        split_filter = SPLIT_FILTERS[options.split]
        raise ValueError(
            f"no scene in {len(files)} logs of {logs_dir} passes the {options.split!r} filter "
            f"({split_filter.num_frames} frames, route required"
            f"{', the given tokens' if options.tokens is not None else ''})"
        )
    writer.close()
    (Path(out_dir) / SIDECAR_FILE).write_text(json.dumps(sidecar, indent=1, sort_keys=True) + "\n")
    return summary

"""A tiny OpenScene log in the real formats: a pickled list of frame dicts with every key NAVSIM reads, a
sensor folder of small JPEGs (8 cameras), and the toy nuPlan map of the map spec's section 7.

The log has 30 recorded frames at 2 Hz along the toy map's +x lanes (the ego at 4 m/s, swaying 0.2 m;
origin O = (664000, 3999000), EPSG:32611, UTM-sized coordinates in float64). Recorded frame 19 is dropped
(its sensor files "were missing"), so the pickle holds 29 frames with a 1.0 s gap between list entries 18
and 19; list entry 5 has no ``roadblock_ids``. Four objects, given here in global coordinates and written
ego-frame as the producer does:

* ``veh``: a vehicle at (O + (20 + 6 t, 1)), heading 0, 6 m/s along +x, in every frame;
* ``ped``: a pedestrian at (O + (30, 6 - 0.2 t)) beside the road, walking -y at 0.2 m/s, missing from list
  entry 10;
* ``cone``: a traffic cone at O + (45, -3), only in list entry 8;
* ``bike``: a bicycle at O + (10 + 2 t, -2.4) on the road's edge whose heading turns through +-pi
  (3.0 + 0.1 t, wrapped).

Traffic lights: lane connector 3000 red in list entries 0..9, not red after; lane connector 9999 (not on the
map) red in every frame. Driving command: straight, left at list entry 10.
"""

from __future__ import annotations

import itertools
import math
import pickle
from pathlib import Path

import numpy as np
from PIL import Image
from pyquaternion import Quaternion

from explorevla_rl import schema
from explorevla_rl.convert.openscene import CAMERA_NAMES, to_global

ORIGIN = np.array([664000.0, 3999000.0])
LOG_NAME = "2021.05.12.22.00.38_veh-35_01008_01518"
NUM_RECORDED = 30
DROPPED = 19  # recorded frame index left out of the pickle
EMPTY_ROUTE_ENTRY = 5  # list entry with no roadblock ids
LEFT_ENTRY = 10  # list entry whose driving command is LEFT
T0_US = 1_620_857_000_000_000
IMAGE_HW = (120, 200)  # original camera size of the fixture
K = np.array([[100.0, 0.0, 99.5], [0.0, 100.0, 59.5], [0.0, 0.0, 1.0]])
LIDAR2EGO_T = np.array([1.5, 0.0, 1.8])
LIDAR2EGO_YAW = 0.1
CAM_TO_LIDAR_R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical -> lidar
CAM_TO_LIDAR_T = np.array([0.5, 0.0, 0.2])
ROUTE = ["100", "300", "200"]
SPLIT = "mini"


def recorded_time_s(index: int) -> float:
    return 0.5 * index


SWAY_M, SWAY_PERIOD_S, SPEED_MPS = 0.2, 10.0, 4.0


def ego_planar(index: int) -> np.ndarray:
    """The designed global rear-axle pose (x, y, heading) of recorded frame ``index``: 4 m/s along +x,
    swaying +-0.2 m across the lane with the heading of that path."""
    t = recorded_time_s(index)
    w = 2 * math.pi / SWAY_PERIOD_S
    return np.array([ORIGIN[0] + 2.0 + SPEED_MPS * t, ORIGIN[1] + SWAY_M * math.sin(w * t),
                     math.atan2(SWAY_M * w * math.cos(w * t), SPEED_MPS)])


def ego_state(index: int, *, tilt: bool = True) -> dict:
    """Global rear-axle position, quaternion (with pitch and roll unless not ``tilt``) and dynamics of
    recorded frame ``index``."""
    x, y, yaw = ego_planar(index)
    pitch, roll = 0.01 * tilt, 0.02 * tilt
    q = (Quaternion(axis=[0, 0, 1], angle=yaw) * Quaternion(axis=[0, 1, 0], angle=pitch)
         * Quaternion(axis=[1, 0, 0], angle=roll))
    return {
        "xyz": np.array([x, y, 10.0]),
        "wxyz": np.array(q.elements, dtype=np.float64),
        "dynamic": [4.0 + 0.01 * index, 0.1, 0.2, -0.05],
    }


def object_states(index: int) -> list[tuple[str, str, np.ndarray, np.ndarray, np.ndarray]]:
    """``(track, class, global (x, y, z, heading), size (l, w, h), global velocity (vx, vy, vz))`` of the
    objects in list entry ``index`` 's recorded frame."""
    rec = index if index < DROPPED else index + 1
    t = recorded_time_s(rec)
    out = [("veh", "vehicle", np.array([ORIGIN[0] + 20 + 6 * t, ORIGIN[1] + 1.0, 0.8, 0.0]),
            np.array([4.5, 2.0, 1.6]), np.array([6.0, 0.0, 0.0]))]
    if index != 10:
        out.append(("ped", "pedestrian", np.array([ORIGIN[0] + 30, ORIGIN[1] + 6 - 0.2 * t, 0.9,
                                                  -math.pi / 2]),
                    np.array([0.8, 0.8, 1.8]), np.array([0.0, -0.2, 0.0])))
    if index == 8:
        out.append(("cone", "traffic_cone", np.array([ORIGIN[0] + 45, ORIGIN[1] - 3, 0.3, 0.2]),
                    np.array([0.3, 0.3, 0.7]), np.zeros(3)))
    heading = (3.0 + 0.1 * t + math.pi) % (2 * math.pi) - math.pi
    out.append(("bike", "bicycle", np.array([ORIGIN[0] + 10 + 2 * t, ORIGIN[1] - 2.4, 0.7, heading]),
                np.array([1.8, 0.6, 1.5]), np.array([2.0, 0.0, 0.0])))
    return out


def lidar2ego_rotation() -> np.ndarray:
    return np.array(Quaternion(axis=[0, 0, 1], angle=LIDAR2EGO_YAW).elements)


def _annotations(index: int, ego: dict) -> dict:
    e2g = Quaternion(ego["wxyz"])
    l2e = Quaternion(lidar2ego_rotation())
    ego_yaw = e2g.yaw_pitch_roll[0]
    boxes, names, vel, tracks = [], [], [], []
    for track, name, state, size, velocity in object_states(index):
        local = e2g.inverse.rotate(np.array([state[0], state[1], state[2]]) - ego["xyz"])
        boxes.append([*local, *size, state[3] - ego_yaw])
        names.append(name)
        vel.append(l2e.inverse.rotate(e2g.inverse.rotate(velocity)))  # the producer's lidar-frame velocity
        tracks.append(track)
    return {
        "gt_boxes": np.array(boxes, dtype=np.float64).reshape(-1, 7),
        "gt_names": np.array(names),
        "gt_velocity_3d": np.array(vel, dtype=np.float64).reshape(-1, 3),
        "instance_tokens": [f"{t}_{index}" for t in tracks],
        "track_tokens": tracks,
    }


TOKEN_BASE = 0xABC000


def frame_token(rec: int, *, base: int = TOKEN_BASE) -> str:
    return f"{base + rec:016x}"


def camera_colour(index: int) -> tuple[int, int, int]:
    """The solid colour of CAM_F0 in list entry ``index`` (other cameras are grey)."""
    return (10 * index % 250, 100, 200)


def build_frames(*, tilt: bool = True, log_name: str = LOG_NAME,
                 token_base: int = TOKEN_BASE) -> list[dict]:
    """The 29 frame dicts of the log (recorded frame `DROPPED` left out).

    With ``tilt`` the ego has a small pitch and roll: the producer rotates boxes into the ego frame in 3D,
    so NAVSIM's planar reading back to global differs from the objects' true positions by a few cm.
    """
    frames = []
    recorded = [r for r in range(NUM_RECORDED) if r != DROPPED]
    for index, rec in enumerate(recorded):
        ego = ego_state(rec, tilt=tilt)
        token = frame_token(rec, base=token_base)
        can_bus = np.zeros(18)
        can_bus[:3], can_bus[3:7] = ego["xyz"], ego["wxyz"]
        command = np.array([0, 1, 0, 0]) if index != LEFT_ENTRY else np.array([1, 0, 0, 0])
        cams = {}
        for cam in CAMERA_NAMES:
            cams[cam] = {
                "data_path": f"{log_name}/{cam}/{token}.jpg",
                "sensor2lidar_rotation": CAM_TO_LIDAR_R.copy(),
                "sensor2lidar_translation": CAM_TO_LIDAR_T.copy(),
                "cam_intrinsic": K.copy(),
                "distortion": np.zeros(5),
            }
        frames.append({
            "token": token, "frame_idx": rec, "timestamp": T0_US + 500_000 * rec,
            "log_name": log_name, "log_token": "4f2c8e1b0a9d7c65", "scene_name": "scene-0001",
            "scene_token": "5e7a1b2c3d4f6a8b", "map_location": "las_vegas",
            "roadblock_ids": [] if index == EMPTY_ROUTE_ENTRY else list(ROUTE), "vehicle_name": "veh-35",
            "can_bus": can_bus, "lidar_path": f"{log_name}/MergedPointCloud/{token}.pcd",
            "lidar2ego_translation": LIDAR2EGO_T.copy(), "lidar2ego_rotation": list(lidar2ego_rotation()),
            "ego2global_translation": ego["xyz"].copy(), "ego2global_rotation": ego["wxyz"].copy(),
            "ego_dynamic_state": list(ego["dynamic"]),
            "traffic_lights": [(3000, index <= 9), (9999, True)],
            "driving_command": command, "cams": cams,
            "sample_prev": frames[-1]["token"] if frames else None, "sample_next": None,
            "ego2global": np.eye(4), "lidar2ego": np.eye(4), "lidar2global": np.eye(4),
            "anns": _annotations(index, ego),
        })
    for a, b in itertools.pairwise(frames):
        a["sample_next"] = b["token"]
    return frames


def write_log(logs_dir: Path, frames: list[dict] | None = None, *, name: str = LOG_NAME) -> Path:
    logs_dir.mkdir(parents=True, exist_ok=True)
    path = logs_dir / f"{name}.pkl"
    with path.open("wb") as fh:
        pickle.dump(build_frames() if frames is None else frames, fh)
    return path


def write_sensors(sensors_dir: Path, frames: list[dict], *, cameras=("CAM_F0",)) -> None:
    """Small JPEGs (120 x 200) for ``cameras`` of every frame: CAM_F0 solid `camera_colour`."""
    for index, frame in enumerate(frames):
        for cam in cameras:
            path = sensors_dir / frame["cams"][cam]["data_path"]
            path.parent.mkdir(parents=True, exist_ok=True)
            colour = camera_colour(index) if cam == "CAM_F0" else (128, 128, 128)
            Image.new("RGB", (IMAGE_HW[1], IMAGE_HW[0]), colour).save(path, quality=95)


def write_dataset_inputs(root: Path) -> dict[str, Path]:
    """``logs/``, ``sensors/`` and ``maps/`` (toy GeoPackage) under ``root``; returns the three folders."""
    from explorevla_rl.convert.nuplan_map import write_toy_gpkg

    frames = build_frames()
    logs, sensors, maps = root / "logs", root / "sensors", root / "maps"
    write_log(logs, frames)
    write_sensors(sensors, frames, cameras=CAMERA_NAMES)
    write_toy_maps(maps, write_toy_gpkg)
    return {"logs": logs, "sensors": sensors, "maps": maps}


def write_toy_maps(maps: Path, write_toy_gpkg) -> None:
    """The toy map as ``maps/us-nv-las-vegas-strip/<version>/map.gpkg`` plus ``nuplan-maps-v1.0.json``."""
    import json

    version = "9.12.1817"
    folder = maps / "us-nv-las-vegas-strip" / version
    folder.mkdir(parents=True, exist_ok=True)
    write_toy_gpkg(folder / "map.gpkg")
    locations = ("us-nv-las-vegas-strip", "us-ma-boston", "us-pa-pittsburgh-hazelwood", "sg-one-north")
    (maps / "nuplan-maps-v1.0.json").write_text(json.dumps(
        {name: {"version": version, "layers": {}} for name in locations}))


# --------------------------------------------------------------------------------------------------
# the toy map excerpt of the map spec (section 7.3), for tests that exercise the converter alone
class ToyMapExcerpt:
    """What ``NuPlanMap.scene_map`` returns on the toy map (route 100 -> 300 -> 200), as a plain object."""

    def __init__(self) -> None:
        def box(x0, x1, y0=-2.0, y1=2.0):
            return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) + ORIGIN

        self.polygon_xy = [box(0, 50), box(60, 110), box(0, 50), box(60, 110), box(50, 60),
                           box(49, 61, -3.0, 3.0)]
        self.polygon_layer = [int(schema.MapLayer.ROADBLOCK)] * 2 + [int(schema.MapLayer.LANE)] * 2 + [
            int(schema.MapLayer.LANE_CONNECTOR), int(schema.MapLayer.INTERSECTION)]
        self.polygon_tokens = ["100", "200", "1000", "2000", "3000", "400"]
        self.polygon_on_route = [False, False, True, True, True, False]
        xs = np.array([0.0, 25.0, 50.0, 50.0, 60.0, 60.0, 110.0])
        self.centerline = np.stack([xs + ORIGIN[0], np.full(7, ORIGIN[1]), np.zeros(7)], axis=-1)
        self.lane_connector_polygon_index = {"3000": 4}
        self.speed_limit_mps = 13.4
        self.route_roadblock_ids = list(ROUTE)
        self.starting_lane_id = "1000"


class ToyMap:
    """Stands in for ``NuPlanMap`` in converter-only tests: every query gets `ToyMapExcerpt`."""

    def __init__(self) -> None:
        self.calls: list[dict] = []

    def scene_map(self, *, ego_pose, route_roadblock_ids, radius_m):
        self.calls.append({"ego_pose": np.array(ego_pose), "route": list(route_roadblock_ids),
                           "radius_m": radius_m})
        return ToyMapExcerpt()


def write_depth_maps(depth_root: Path, frames: list[dict]) -> None:
    """16-bit PNG depth maps (millimetres) for CAM_F0 of every frame, as docs/depth_maps.md lays them out:
    a ground-plane-like ramp from 60 m at the top row to 2 m at the bottom row, plus 0.1 m per list entry."""
    rows = np.linspace(60.0, 2.0, IMAGE_HW[0])[:, None] * np.ones((1, IMAGE_HW[1]))
    for index, frame in enumerate(frames):
        path = depth_root / Path(frame["cams"]["CAM_F0"]["data_path"]).with_suffix(".png")
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.round((rows + 0.1 * index) * 1000).astype(np.uint16)).save(path)


def navsim_track_loop(boxes, velocities, tokens, ego_poses):
    """NAVSIM's per-track loop (`StateInterpolator`): np.interp over the sightings, heading unwrapped.

    The reference the vectorized `interpolate_tracks` is tested (and benchmarked) against: per track token,
    ``(inside bool [51], values [51, 5])`` with values (x, y, heading, vx, vy) global at 10 Hz.
    """
    out = {}
    for token in dict.fromkeys(t for ts in tokens for t in ts):
        times, states = [], []
        for k in range(len(boxes)):
            if token in tokens[k]:
                i = tokens[k].index(token)
                pose = to_global(ego_poses[k], boxes[k][i:i + 1, [0, 1, 6]])[0]
                c, s = math.cos(ego_poses[k, 2]), math.sin(ego_poses[k, 2])
                v = velocities[k][i]
                times.append(0.5 * k)
                states.append([*pose, c * v[0] - s * v[1], s * v[0] + c * v[1]])
        states = np.array(states)
        states[:, 2] = np.unwrap(states[:, 2])
        t = np.arange(51) * 0.1
        if len(times) == 1:
            out[token] = (np.ones(51, dtype=bool), np.repeat(states, 51, axis=0))
            continue
        inside = (t >= times[0] - 1e-9) & (t <= times[-1] + 1e-9)
        values = np.stack([np.interp(t, times, states[:, j]) for j in range(5)], axis=-1)
        out[token] = (inside, values)
    return out

"""A tiny hand-made nuScenes release (v1.0-mini layout: the 13 JSON tables, CAM_FRONT JPEGs, map masks).

Two scenes whose names are in nuscenes-devkit's mini splits, so the converter's split lookup is real:

* ``scene-0061`` (mini_train -> ``train``), 13 keyframes 0.5 s apart: the ego drives straight with heading
  30 degrees from (100, 200), along-track ``s(t) = 5 t + 0.5 t^2`` (5 m/s, 1 m/s^2). A car drives ahead in
  the same lane (20 m ahead at t = 0, 4 m/s), a pedestrian is annotated on keyframes 4..6 only (walking
  +x at 2 m/s, its yaw crossing +-pi), a traffic cone only on keyframe 3.
* ``scene-0103`` (mini_val -> ``val``), 12 keyframes: the ego turns left at 6 m/s on a circle of radius
  20 m (yaw rate 0.3 rad/s) from the origin, heading east; a parked bus.

Every number a test checks is a function here (`ego_s_m`, `car_position`, ...), computed from these
kinematics, not read back from the converter.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from PIL import Image

VERSION = "v1.0-mini"
IMAGE_HW = (16, 32)
STEP_US = 500_000
SCENE_A, SCENE_B = "scene-0061", "scene-0103"
NUM_SAMPLES = {SCENE_A: 13, SCENE_B: 12}
START_US = {SCENE_A: 1_533_151_603_000_000, SCENE_B: 1_533_151_703_000_000}
HEADING_A_RAD = math.pi / 6
ORIGIN_A = np.array([100.0, 200.0])
RADIUS_B_M, SPEED_B_MPS = 20.0, 6.0
LIDAR_XYZ = [0.94, 0.0, 1.84]
LIDAR_ROTATION = [math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5)]  # yaw -90 deg: lidar x points to the ego's right
CAMERA_XYZ = [1.70, 0.02, 1.51]
CAMERA_ROTATION = [0.5, -0.5, 0.5, -0.5]  # optical frame: z forward, x right, y down
CAMERA_INTRINSIC = [[20.0, 0.0, 16.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]]
# nuScenes box size is (width, length, height)
CAR_SIZE_WLH = [1.9, 4.5, 1.6]
PED_SIZE_WLH = [0.6, 0.7, 1.8]
CONE_SIZE_WLH = [0.4, 0.4, 0.9]
BUS_SIZE_WLH = [2.9, 11.0, 3.4]
PED_KEYFRAMES = (4, 5, 6)
PED_YAW_RAD = (3.0, -3.0, -3.0)
CONE_KEYFRAME = 3
CONE_XY = (130.0, 210.0)
BUS_XY = (10.0, -6.0)


def _quat_yaw(yaw_rad: float) -> list[float]:
    return [math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]


def sample_time_s(i: int) -> float:
    return 0.5 * i


def ego_s_m(t_s: float) -> float:
    """Along-track distance of the scene-A ego at time t."""
    return 5.0 * t_s + 0.5 * t_s**2


def ego_pose(scene: str, i: int) -> tuple[float, float, float]:
    """Rear-axle pose (x, y, yaw) of keyframe i."""
    t = sample_time_s(i)
    if scene == SCENE_A:
        xy = ORIGIN_A + ego_s_m(t) * np.array([math.cos(HEADING_A_RAD), math.sin(HEADING_A_RAD)])
        return float(xy[0]), float(xy[1]), HEADING_A_RAD
    phi = SPEED_B_MPS / RADIUS_B_M * t
    return RADIUS_B_M * math.sin(phi), RADIUS_B_M * (1 - math.cos(phi)), phi


def car_position(i: int) -> tuple[float, float]:
    """The scene-A car's box centre at keyframe i: 20 m ahead of the start, 4 m/s along the heading."""
    s = 20.0 + 4.0 * sample_time_s(i)
    xy = ORIGIN_A + s * np.array([math.cos(HEADING_A_RAD), math.sin(HEADING_A_RAD)])
    return float(xy[0]), float(xy[1])


def ped_position(i: int) -> tuple[float, float]:
    return 120.0 + (i - PED_KEYFRAMES[0]), 180.0


def image_colour(scene: str, i: int) -> tuple[int, int, int]:
    """A flat colour per CAM_FRONT keyframe (flat colours survive JPEG within a few levels)."""
    base = 0 if scene == SCENE_A else 120
    return (base + 8 * i, 200 - 10 * i, 40 + 5 * i)


def sample_token(scene: str, i: int) -> str:
    return f"{'a' if scene == SCENE_A else 'b'}sample{i:02d}"


def write_nuscenes_fixture(root: str | Path) -> Path:
    """Write the release under ``root`` (tables in ``root/v1.0-mini``); returns ``root``."""
    root = Path(root)
    tables: dict[str, list[dict]] = {name: [] for name in (
        "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
        "scene", "sample", "sample_data", "sample_annotation", "map")}
    tables["category"] = [
        {"token": f"cat-{name}", "name": name, "description": name}
        for name in ("vehicle.car", "vehicle.bus.rigid", "human.pedestrian.adult",
                     "movable_object.trafficcone")
    ]
    tables["attribute"] = [{"token": "attr-moving", "name": "vehicle.moving", "description": "moving"}]
    tables["visibility"] = [{"token": "4", "level": "v80-100", "description": "visibility 80-100 %"}]
    tables["sensor"] = [
        {"token": "sensor-cam-front", "channel": "CAM_FRONT", "modality": "camera"},
        {"token": "sensor-lidar-top", "channel": "LIDAR_TOP", "modality": "lidar"},
    ]
    tables["calibrated_sensor"] = [
        {"token": "cs-cam-front", "sensor_token": "sensor-cam-front", "translation": CAMERA_XYZ,
         "rotation": CAMERA_ROTATION, "camera_intrinsic": CAMERA_INTRINSIC},
        {"token": "cs-lidar-top", "sensor_token": "sensor-lidar-top", "translation": LIDAR_XYZ,
         "rotation": LIDAR_ROTATION, "camera_intrinsic": []},
    ]
    locations = {SCENE_A: "singapore-onenorth", SCENE_B: "singapore-hollandvillage"}
    (root / "maps").mkdir(parents=True, exist_ok=True)
    for scene, location in locations.items():
        log = f"log-{scene}"
        tables["log"].append({"token": log, "logfile": f"n015-{scene}", "vehicle": "n015",
                              "date_captured": "2018-08-01", "location": location})
        mask = f"maps/mask-{location}.png"
        Image.fromarray(np.zeros((4, 4), dtype=np.uint8)).save(root / mask)
        tables["map"].append({"token": f"map-{location}", "log_tokens": [log], "category": "semantic_prior",
                              "filename": mask})
        _write_scene(root, tables, scene, log)
    _annotations(tables)
    table_dir = root / VERSION
    table_dir.mkdir(parents=True, exist_ok=True)
    for name, records in tables.items():
        (table_dir / f"{name}.json").write_text(json.dumps(records, indent=0))
    return root


def _write_scene(root: Path, tables: dict, scene: str, log: str) -> None:
    n = NUM_SAMPLES[scene]
    tokens = [sample_token(scene, i) for i in range(n)]
    descriptions = {SCENE_A: "Straight road, overtake parked car",
                    SCENE_B: "Night, left turn at intersection"}
    tables["scene"].append({"token": f"tok-{scene}", "name": scene, "description": descriptions[scene],
                            "log_token": log, "nbr_samples": n, "first_sample_token": tokens[0],
                            "last_sample_token": tokens[-1]})
    image_dir = root / "samples" / "CAM_FRONT"
    image_dir.mkdir(parents=True, exist_ok=True)
    for channel, cs in (("CAM_FRONT", "cs-cam-front"), ("LIDAR_TOP", "cs-lidar-top")):
        sd_tokens = [f"sd-{channel}-{tok}" for tok in tokens]
        for i, tok in enumerate(tokens):
            t_us = START_US[scene] + i * STEP_US
            x, y, yaw = ego_pose(scene, i)
            pose_token = f"ep-{channel}-{tok}"
            tables["ego_pose"].append({"token": pose_token, "timestamp": t_us, "translation": [x, y, 0.0],
                                       "rotation": _quat_yaw(yaw)})
            if channel == "CAM_FRONT":
                filename = f"samples/CAM_FRONT/{scene}__CAM_FRONT__{t_us}.jpg"
                rgb = np.empty((*IMAGE_HW, 3), dtype=np.uint8)
                rgb[:] = image_colour(scene, i)
                Image.fromarray(rgb).save(root / filename, quality=95)
                fmt, (h, w) = "jpg", IMAGE_HW
            else:
                filename, fmt, (h, w) = f"samples/LIDAR_TOP/{scene}__LIDAR_TOP__{t_us}.pcd.bin", "pcd", (0, 0)
            tables["sample_data"].append({
                "token": sd_tokens[i], "sample_token": tok, "ego_pose_token": pose_token,
                "calibrated_sensor_token": cs, "timestamp": t_us, "fileformat": fmt, "is_key_frame": True,
                "height": h, "width": w, "filename": filename,
                "prev": sd_tokens[i - 1] if i > 0 else "", "next": sd_tokens[i + 1] if i + 1 < n else "",
            })
    for i, tok in enumerate(tokens):
        tables["sample"].append({"token": tok, "timestamp": START_US[scene] + i * STEP_US,
                                 "scene_token": f"tok-{scene}", "prev": tokens[i - 1] if i > 0 else "",
                                 "next": tokens[i + 1] if i + 1 < n else ""})


def _instance(tables: dict, name: str, category: str, boxes: list[tuple[int, list, list, float]],
              scene: str) -> None:
    """Add an instance annotated at ``boxes``: (keyframe, translation, size wlh, yaw)."""
    ann_tokens = [f"ann-{name}-{i}" for i, *_ in boxes]
    tables["instance"].append({"token": f"inst-{name}", "category_token": f"cat-{category}",
                               "nbr_annotations": len(boxes), "first_annotation_token": ann_tokens[0],
                               "last_annotation_token": ann_tokens[-1]})
    for k, (i, xyz, size, yaw) in enumerate(boxes):
        tables["sample_annotation"].append({
            "token": ann_tokens[k], "sample_token": sample_token(scene, i), "instance_token": f"inst-{name}",
            "visibility_token": "4", "attribute_tokens": [], "translation": xyz, "size": size,
            "rotation": _quat_yaw(yaw), "num_lidar_pts": 10, "num_radar_pts": 1,
            "prev": ann_tokens[k - 1] if k > 0 else "",
            "next": ann_tokens[k + 1] if k + 1 < len(boxes) else "",
        })


def _annotations(tables: dict) -> None:
    car = [(i, [*car_position(i), 0.8], CAR_SIZE_WLH, HEADING_A_RAD) for i in range(NUM_SAMPLES[SCENE_A])]
    _instance(tables, "car", "vehicle.car", car, SCENE_A)
    ped = [(i, [*ped_position(i), 0.9], PED_SIZE_WLH, yaw) for i, yaw in zip(PED_KEYFRAMES, PED_YAW_RAD)]
    _instance(tables, "ped", "human.pedestrian.adult", ped, SCENE_A)
    cone = [(CONE_KEYFRAME, [*CONE_XY, 0.45], CONE_SIZE_WLH, 0.0)]
    _instance(tables, "cone", "movable_object.trafficcone", cone, SCENE_A)
    bus = [(i, [*BUS_XY, 1.7], BUS_SIZE_WLH, 0.5) for i in range(NUM_SAMPLES[SCENE_B])]
    _instance(tables, "bus", "vehicle.bus.rigid", bus, SCENE_B)

"""NAVSIM conversion costs, side by side: the vectorized 10 Hz track interpolation against NAVSIM's per-track
loop, and where the time of one converted scene goes (camera images at the real 1920 x 1080 size, agents,
map excerpt, scene assembly).

    python benchmarks/bench_navsim.py [--tracks 100] [--repeats 20]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from explorevla_rl.convert import navsim
from explorevla_rl.convert.depth import DepthSource
from explorevla_rl.convert.nuplan_map import NuPlanMap
from explorevla_rl.convert.openscene import (
    SPLIT_FILTERS,
    ego_pose,
    interpolate_tracks,
    window_log,
)
from tests.convert import fixtures_openscene as fx


def random_keyframes(num_tracks: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    seen = rng.random((num_tracks, 11)) < 0.8
    base = rng.normal(size=(num_tracks, 7)) * [40, 40, 1, 1, 1, 1, 3]
    boxes, velocities, tokens, names = [], [], [], []
    for k in range(11):
        rows = np.flatnonzero(seen[:, k])
        b = base[rows] + k * np.array([1.0, 0.5, 0, 0, 0, 0, 0.1])
        b[:, 3:6] = np.abs(b[:, 3:6]) + 0.5
        boxes.append(b)
        velocities.append(rng.normal(size=(len(rows), 3)))
        tokens.append([f"t{r}" for r in rows])
        names.append(["vehicle"] * len(rows))
    ego = np.column_stack([664000 + rng.normal(size=11), 3999000 + rng.normal(size=11), rng.normal(size=11)])
    return boxes, velocities, tokens, names, ego


def median_s(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tracks", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()

    boxes, velocities, tokens, names, ego = random_keyframes(args.tracks)
    vec = median_s(lambda: interpolate_tracks(boxes=boxes, names=names, velocities=velocities,
                                              track_tokens=tokens, ego_poses=ego), args.repeats)
    loop = median_s(lambda: fx.navsim_track_loop(boxes, velocities, tokens, ego), args.repeats)
    print(f"10 Hz tracks, {args.tracks} tracks x 11 keyframes: vectorized {vec * 1e3:.2f} ms, per-track loop "
          f"{loop * 1e3:.2f} ms, ratio {loop / vec:.1f}x")

    from PIL import Image

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        d = fx.write_dataset_inputs(root)
        frames = fx.build_frames()
        for f in frames:  # real-size camera images (1920 x 1080 JPEG, noisy so they do not compress away)
            path = d["sensors"] / f["cams"]["CAM_F0"]["data_path"]
            noise = np.random.default_rng(0).integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
            Image.fromarray(noise).save(path, quality=85)
        window = window_log(frames, SPLIT_FILTERS["navtrain"], log_file="fixture")[0]
        nuplan_map = NuPlanMap.open(d["maps"], "us-nv-las-vegas-strip")
        nuplan_map.scene_map(ego_pose=ego_pose(window.current), route_roadblock_ids=fx.ROUTE)  # warm caches
        excerpt = nuplan_map.scene_map(ego_pose=ego_pose(window.current), route_roadblock_ids=fx.ROUTE)
        hw = (64, 112)
        parts = {
            "3 CAM_F0 images (1920 x 1080 -> 64 x 112)": lambda: [
                navsim._load_image(d["sensors"], window, i, hw) for i in (2, 3, 4)],
            "agents at 10 Hz": lambda: navsim._window_tracks(window, "ego"),
            "map excerpt (toy map)": lambda: nuplan_map.scene_map(ego_pose=ego_pose(window.current),
                                                                  route_roadblock_ids=fx.ROUTE),
            "whole window_to_scene (map excerpt given)": lambda: navsim.window_to_scene(
                window, sensors_dir=d["sensors"], scene_map=excerpt, image_hw=hw, depth=DepthSource(None)),
        }
        for name, fn in parts.items():
            print(f"{name}: {median_s(fn, max(3, args.repeats // 4)) * 1e3:.1f} ms")

        windows = window_log(frames, SPLIT_FILTERS["navtrain"], log_file="fixture")

        def log_scenes(cache):
            for w in windows:
                navsim.window_to_scene(w, sensors_dir=d["sensors"], scene_map=excerpt, image_hw=hw,
                                       depth=DepthSource(None), frame_cache=cache)

        cold = median_s(lambda: log_scenes(None), 3)
        warm = median_s(lambda: log_scenes(OrderedDict()), 3)
        print(f"{len(windows)} overlapping navtrain windows of one log: decoding every frame per window "
              f"{cold * 1e3:.0f} ms, frames shared between windows {warm * 1e3:.0f} ms, "
              f"ratio {cold / warm:.1f}x")


if __name__ == "__main__":
    main()

"""Synthetic-world generation speed: world building vs rendering per road type, and a whole dataset
written with 1 and 2 worker processes (side by side in one run).

    python benchmarks/bench_generate.py [--num-scenes 200] [--image-size 64 112]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch

from explorevla_rl.scenes.synthetic.generate import generate_dataset
from explorevla_rl.scenes.synthetic.roads import ROAD_TYPES
from explorevla_rl.scenes.synthetic.world import build_world, generate_scene


def _per_scene(fn, seeds) -> tuple[float, float]:
    """Wall and CPU (process) seconds per call; CPU time is what a loaded shared machine does not inflate."""
    start, cpu = time.perf_counter(), time.process_time()
    for s in seeds:
        fn(s)
    return (time.perf_counter() - start) / len(seeds), (time.process_time() - cpu) / len(seeds)


def bench_generate(ctx) -> dict:
    """For `bench_scenes.py`'s MEASUREMENTS: generate 20 scenes (5 of each road type) at ``ctx.image_hw``
    in one process; returns the median time per scene and scenes per second."""
    times = []
    for i in range(20):
        start = time.perf_counter()
        generate_scene(seed=10_000 + i, road_type=ROAD_TYPES[i % len(ROAD_TYPES)], image_hw=ctx.image_hw)
        times.append(time.perf_counter() - start)
    times.sort()
    median = times[len(times) // 2]
    return {"median_ms": 1e3 * median, "p90_ms": 1e3 * times[int(0.9 * (len(times) - 1))],
            "scenes_per_s": 1.0 / median}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-scenes", type=int, default=200)
    parser.add_argument("--per-type", type=int, default=20)
    parser.add_argument("--image-size", type=int, nargs=2, default=[64, 112])
    args = parser.parse_args()
    torch.set_num_threads(1)
    hw = tuple(args.image_size)
    seeds = range(100, 100 + args.per_type)
    print(f"per scene, one process, image {hw[0]}x{hw[1]} ({args.per_type} scenes per road type)")
    print(f"{'road type':<14}{'world ms':>10}{'full ms':>10}{'world cpu ms':>14}{'full cpu ms':>13}"
          f"{'render share (cpu)':>20}")
    for road_type in ROAD_TYPES:
        world, world_cpu = _per_scene(lambda s, rt=road_type: build_world(seed=s, road_type=rt), seeds)
        full, full_cpu = _per_scene(lambda s, rt=road_type: generate_scene(seed=s, road_type=rt, image_hw=hw),
                                    seeds)
        print(f"{road_type:<14}{world * 1e3:>10.1f}{full * 1e3:>10.1f}{world_cpu * 1e3:>14.1f}"
              f"{full_cpu * 1e3:>13.1f}{(full_cpu - world_cpu) / full_cpu:>20.0%}")
    print(f"(load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)")
    results = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            generate_dataset(tmp, num_scenes=args.num_scenes, seed=0, image_hw=hw, workers=workers)
            results[workers] = time.perf_counter() - start
    print(f"\ndataset of {args.num_scenes} scenes written (MCAP), image {hw[0]}x{hw[1]}:")
    for workers, took in results.items():
        print(f"  {workers} worker(s): {took:6.1f} s = {args.num_scenes / took:5.1f} scenes/s "
              f"-> 1,000 scenes in {1000 / (args.num_scenes / took) / 60:4.1f} min")
    print(f"  speed-up 2 workers vs 1: {results[1] / results[2]:.2f}x")


if __name__ == "__main__":
    main()

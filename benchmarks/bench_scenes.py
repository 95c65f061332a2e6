"""Scene I/O speed: random reads from MCAP, cached batches, cache build, measured side by side in one run.

Each measurement is one ``bench_*`` function taking the shared `Context` and returning a dict of numbers;
`MEASUREMENTS` lists them in the order they run. Add a measurement by writing a function and appending it
there (scene generation speed, ``bench_generate``, belongs to the synthetic world: the marked place).

Measurements (median and p90 over repeats, warm page cache):

* ``open``: open a log (footer, summary CRC, summary, metadata);
* ``read_one``: random read of one scene from MCAP through an open reader, no decoded chunk kept (every read
  decompresses its chunk, checks its CRC and decodes the scene); target < 5 ms;
* ``read_one_dataset``: the same through ``SceneDataset.read`` (readers kept open per file);
* ``cached_batch_first``: the first three such batches after opening the dataset;
* ``cached_batch``: ``SceneDataset.batch`` of 256 random scenes from the memmap cache after one pass over
  the dataset (every later epoch); target < 20 ms;
* ``copy_floor``: cloning a buffer of the batch's size (the memory-bandwidth floor of a gather);
* ``decoded_batch``: the same 256 scenes decoded from MCAP and padded with ``stack_scenes`` (no cache), the
  baseline the cache replaces;
* ``cache_build``: building the cache of the whole dataset once;
* ``bench_generate`` (from ``bench_generate.py``, when the synthetic world is installed): scenes per second.

Usage:
    python benchmarks/bench_scenes.py [--scenes 512] [--per-log 64] [--hw 64 112] [--repeats 30]
        [--synthetic] [--dataset DIR] [--markdown benchmarks/results/scenes_io.md]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from explorevla_rl import schema
from explorevla_rl.scenes import LogReader, Scene, SceneDataset, write_dataset


@dataclass
class Context:
    """What the measurements share: the dataset, its size, the random generator and the repeat count."""

    root: Path
    num_scenes: int
    repeats: int
    batch_size: int = 256
    generator: torch.Generator = field(default_factory=lambda: torch.Generator().manual_seed(0))
    image_hw: tuple[int, int] = (64, 112)


def _stats_ms(times_s: list[float]) -> dict[str, float]:
    ordered = sorted(times_s)
    return {
        "median_ms": 1e3 * statistics.median(ordered),
        "p90_ms": 1e3 * ordered[int(0.9 * (len(ordered) - 1))],
    }


def _time(fn: Callable[[], object], repeats: int, *, warmup: int = 2) -> dict[str, float]:
    """Wall-clock median and p90, plus the median process CPU time (``cpu_ms``), which other jobs on a
    shared machine inflate much less than the wall clock."""
    for _ in range(warmup):
        fn()
    times, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return {**_stats_ms(times), "cpu_ms": 1e3 * statistics.median(cpu)}


# --------------------------------------------------------------------------------------------------
def bench_scene(seed: int, *, image_hw: tuple[int, int], log_name: str) -> Scene:
    """A scene of typical size (30 agents, 60 polygons of 20 vertices, 120 centerline points, 4 lights) with
    smooth images plus noise (compresses about like rendered frames)."""
    gen = torch.Generator().manual_seed(seed)
    h, w = image_hw
    scene = Scene.blank(
        num_agents=30,
        num_polygons=60,
        num_vertices=20,
        num_centerline=120,
        num_lights=4,
        num_reference=50,
        image_hw=image_hw,
        token=f"bench_{seed:06d}",
    )
    ramp = torch.linspace(0, 200, w).expand(h, w)
    noise = torch.randint(0, 24, (2, 3, h, w), generator=gen)
    scene.camera_image = (ramp + noise).clamp(0, 255).to(torch.uint8)
    scene.future_image = scene.camera_image[-1:].clone()
    scene.camera_depth_m = torch.linspace(80, 2, h)[:, None].expand(2, h, w) + torch.rand(
        2, h, w, generator=gen
    )
    scene.future_depth_m = scene.camera_depth_m[-1:].clone()
    scene.agent_pose = torch.randn(30, schema.NUM_CONTEXT_FRAMES, 3, generator=gen, dtype=torch.float64) * 30
    scene.agent_present = torch.ones(30, schema.NUM_CONTEXT_FRAMES, dtype=torch.bool)
    scene.polygon_xy = torch.randn(60, 20, 2, generator=gen, dtype=torch.float64) * 50
    scene.ego_pose = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    scene.timestamp_us = torch.tensor(seed * 500_000)
    scene.log_name, scene.scene_type = log_name, ("straight", "curve", "intersection", "merge")[seed % 4]
    return scene


def make_dataset(root: Path, *, num_scenes: int, per_log: int, image_hw: tuple[int, int]) -> Path:
    scenes = [
        bench_scene(i, image_hw=image_hw, log_name=f"log_{i // per_log:04d}") for i in range(num_scenes)
    ]
    cut = int(0.8 * num_scenes)
    for s in scenes[cut:]:
        s.data_split = "test"
    return write_dataset(root, {"train": scenes[:cut], "test": scenes[cut:]})


# --------------------------------------------------------------------------------------------------
def bench_open(ctx: Context) -> dict:
    files = sorted((ctx.root / "logs").glob("*.mcap"))
    return _time(lambda: LogReader(files[0]).close(), ctx.repeats)


def bench_read_one(ctx: Context) -> dict:
    ds = SceneDataset(ctx.root, cache=False)
    readers = {f: LogReader(ctx.root / f, cached_chunks=0) for f in sorted(set(ds.files))}
    picks = torch.randint(0, len(ds), (ctx.repeats + 2,), generator=ctx.generator).tolist()
    it = iter(picks)

    def one():
        i = next(it)
        return readers[ds.files[i]].read(ds.tokens[i])

    out = _time(one, ctx.repeats)
    size = sum((ctx.root / f).stat().st_size for f in readers) / len(ds)
    return {**out, "bytes_per_scene": size}


def bench_read_one_dataset(ctx: Context) -> dict:
    ds = SceneDataset(ctx.root, cache=False)
    picks = iter(torch.randint(0, len(ds), (ctx.repeats + 2,), generator=ctx.generator).tolist())
    return _time(lambda: ds.read(next(picks)), ctx.repeats)


def bench_cache_build(ctx: Context) -> dict:
    shutil.rmtree(ctx.root / "cache", ignore_errors=True)
    start = time.perf_counter()
    SceneDataset(ctx.root).cache()
    elapsed = time.perf_counter() - start
    return {"total_s": elapsed, "scenes_per_s": ctx.num_scenes / elapsed}


def bench_cached_batch_first(ctx: Context) -> dict:
    """The first cached batches after opening (memmap pages, per-scene string objects made on first use)."""
    ds = SceneDataset(ctx.root)
    ds.cache()
    rows = iter([torch.randint(0, len(ds), (ctx.batch_size,), generator=ctx.generator) for _ in range(3)])
    return _time(lambda: ds.batch(next(rows)), 3, warmup=0)


def bench_cached_batch(ctx: Context) -> dict:
    """Steady state: after one pass over the dataset (every later epoch of training)."""
    ds = SceneDataset(ctx.root)
    for start in range(0, len(ds), ctx.batch_size):
        ds.batch(list(range(start, min(start + ctx.batch_size, len(ds)))))
    rows = [
        torch.randint(0, len(ds), (ctx.batch_size,), generator=ctx.generator) for _ in range(ctx.repeats + 2)
    ]
    it = iter(rows)
    return _time(lambda: ds.batch(next(it)), ctx.repeats)


def bench_copy_floor(ctx: Context) -> dict:
    """Copying as many bytes as a cached batch gathers (this machine's memory-bandwidth floor)."""
    ds = SceneDataset(ctx.root)
    cache = ds.cache()
    row_bytes = sum(v[0].numel() * v.element_size() for _, v in cache._fields)
    source = torch.ones(row_bytes * ctx.batch_size, dtype=torch.uint8)
    return {**_time(source.clone, ctx.repeats), "mib": row_bytes * ctx.batch_size / 2**20}


def bench_decoded_batch(ctx: Context) -> dict:
    ds = SceneDataset(ctx.root, cache=False)
    repeats = max(3, ctx.repeats // 10)
    rows = iter(
        [torch.randint(0, len(ds), (ctx.batch_size,), generator=ctx.generator) for _ in range(repeats + 1)]
    )
    return _time(lambda: ds.batch(next(rows)), repeats, warmup=1)


def bench_decode_only_batch(ctx: Context) -> dict:
    """Decoding the 256 scenes without padding/stacking (how much of ``decoded_batch`` is MCAP)."""
    ds = SceneDataset(ctx.root, cache=False)
    repeats = max(3, ctx.repeats // 10)
    rows = iter(
        [
            torch.randint(0, len(ds), (ctx.batch_size,), generator=ctx.generator).tolist()
            for _ in range(repeats + 1)
        ]
    )
    return _time(lambda: [ds.read(i) for i in next(rows)], repeats, warmup=1)


MEASUREMENTS: list[Callable[[Context], dict]] = [
    bench_open,
    bench_read_one,
    bench_read_one_dataset,
    bench_cache_build,
    bench_cached_batch_first,
    bench_cached_batch,
    bench_copy_floor,
    bench_decode_only_batch,
    bench_decoded_batch,
    # --- scene generation speed (bench_generate, synthetic world) goes here ---
]
try:  # the synthetic world's measurement lives beside this script (benchmarks/bench_generate.py)
    from bench_generate import bench_generate
except ModuleNotFoundError as err:
    if err.name not in ("bench_generate", "explorevla_rl.scenes.synthetic"):
        raise
    print(f"(no scene-generation measurement: {err})")
else:
    MEASUREMENTS.append(bench_generate)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=512)
    parser.add_argument("--per-log", type=int, default=64, help="scenes per log file")
    parser.add_argument("--hw", type=int, nargs=2, default=(64, 112), metavar=("H", "W"))
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--dataset", default=None, help="use (or create) this dataset directory")
    parser.add_argument(
        "--synthetic",
        action="store_true",
        help="create the dataset with the synthetic world (generate_dataset) instead of bench scenes",
    )
    parser.add_argument("--markdown", default=None, help="append the results table to this file")
    args = parser.parse_args()
    torch.set_num_threads(1)

    workdir = Path(args.dataset) if args.dataset else Path(tempfile.mkdtemp(prefix="bench_scenes_"))
    if not (workdir / "index.json").is_file():
        start = time.perf_counter()
        if args.synthetic:
            from explorevla_rl.scenes.synthetic.generate import generate_dataset

            generate_dataset(workdir, num_scenes=args.scenes, seed=0, image_hw=tuple(args.hw))
        else:
            make_dataset(workdir, num_scenes=args.scenes, per_log=args.per_log, image_hw=tuple(args.hw))
        print(f"wrote {args.scenes} scenes in {time.perf_counter() - start:.1f} s to {workdir}")
    ctx = Context(
        root=workdir,
        num_scenes=len(SceneDataset(workdir, cache=False)),
        repeats=args.repeats,
        image_hw=tuple(args.hw),
    )
    results = {}
    for fn in MEASUREMENTS:
        results[fn.__name__] = fn(ctx)
        print(f"{fn.__name__:24s} " + "  ".join(f"{k}={v:.2f}" for k, v in results[fn.__name__].items()))
    speedup = results["bench_decoded_batch"]["median_ms"] / results["bench_cached_batch"]["median_ms"]
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs at the end")
    print(f"cached batch of {ctx.batch_size} is {speedup:.0f}x faster than decoding it from MCAP")

    if args.markdown:
        lines = [
            f"## Scene I/O ({datetime.date.today().isoformat()}, {platform.machine()}, "
            f"{os.cpu_count()} CPUs visible, torch threads 1)",
            "",
            f"`python benchmarks/bench_scenes.py --scenes {args.scenes} --per-log {args.per_log} "
            f"--hw {args.hw[0]} {args.hw[1]} --repeats {args.repeats}{' --synthetic' * args.synthetic}`"
            f" (load average {os.getloadavg()[0]:.1f})",
            "",
            "| measurement | median ms | p90 ms | median CPU ms | other |",
            "|---|---|---|---|---|",
        ]
        for name, values in results.items():
            other = ", ".join(f"{k} {v:.1f}" for k, v in values.items() if not k.endswith("_ms"))
            cpu = values.get("cpu_ms", float("nan"))
            lines.append(
                f"| {name} | {values.get('median_ms', float('nan')):.2f} | "
                f"{values.get('p90_ms', float('nan')):.2f} | {cpu:.2f} | {other} |"
            )
        lines += ["", f"Cached batch of {ctx.batch_size} vs decoded from MCAP: {speedup:.0f}x.", ""]
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        with open(args.markdown, "a") as out:
            out.write("\n".join(lines) + "\n")
    if not args.dataset:
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    main()

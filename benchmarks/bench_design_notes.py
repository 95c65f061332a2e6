"""The ratios that design comments in the code rely on, measured side by side (one process, one thread).

* ``gc``: one full cyclic garbage collection once torch is imported, against one 4,096-row `PDMScorer`
  call (why `scoring.gc_pause` pauses the collector during a call);
* ``slice``: slicing a `Scene` batch (every field, images included) against `scoring.workers.scene_view`
  (the scored fields only);
* ``sort``: a stable sort of int64 keys against the same keys as int32 (`scoring.spatial_index`);
* ``select``: `scenes.cache`'s ``index_select`` per field against indexing the whole TensorDict at once.

Usage:
    python benchmarks/bench_design_notes.py [--repeats 7] [--out benchmarks/results/design_notes.md]
"""

from __future__ import annotations

import argparse
import datetime
import gc
import os
import platform
import statistics
import timeit

import torch
from tensordict import TensorDict

from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scenes.synthetic import generate_scene
from explorevla_rl.scoring.scorer import PDMScorer
from explorevla_rl.scoring.workers import scene_view


def _median_s(fn, repeats: int) -> float:
    """Median seconds of one call of ``fn`` over ``repeats`` calls (`timeit`, which pauses the collector)."""
    return statistics.median(timeit.repeat(fn, number=1, repeat=repeats))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats per case (median reported)")
    parser.add_argument("--out", default=None, help="append the table to this markdown file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    scenes = stack_scenes([generate_scene(seed=s, road_type="straight", image_hw=(64, 112))
                           for s in range(16)])
    poses = scenes.expert_poses[:, None].expand(16, 256, 8, 3).contiguous()  # 4,096 rows
    scorer = PDMScorer("v1")
    scorer(scenes, poses)  # warm up
    rows = []
    collect = _median_s(gc.collect, args.repeats)
    call = _median_s(lambda: scorer(scenes, poses), max(3, args.repeats // 2))
    rows.append(("gc", "full gc.collect()", collect, "PDMScorer call, 4,096 rows", call))
    rows.append(("slice", "Scene batch [0:8]", _median_s(lambda: scenes[0:8], args.repeats),
                 "scene_view(scenes, 0, 8)", _median_s(lambda: scene_view(scenes, 0, 8), args.repeats)))
    keys = torch.randint(0, 2**30, (2_000_000,))
    k32 = keys.to(torch.int32)
    rows.append(("sort", "stable sort, int64", _median_s(lambda: torch.sort(keys, stable=True), args.repeats),
                 "stable sort, int32", _median_s(lambda: torch.sort(k32, stable=True), args.repeats)))
    fields = {f"f{i}": torch.randn(4096, 64, 16) for i in range(8)}
    td = TensorDict(fields, batch_size=[4096])
    index = torch.randint(0, 4096, (256,))
    rows.append(("select", "TensorDict[index]", _median_s(lambda: td[index], args.repeats),
                 "index_select per field",
                 _median_s(lambda: {k: torch.index_select(v, 0, index) for k, v in fields.items()},
                           args.repeats)))
    lines = [
        f"## Design-note ratios ({datetime.date.today()}, {platform.machine()}, {os.cpu_count()} CPUs, "
        f"torch {torch.__version__}, one thread)",
        "",
        "Command: `python benchmarks/bench_design_notes.py`",
        "",
        "| case | A | A (ms) | B | B (ms) | A / B |",
        "|---|---|---:|---|---:|---:|",
    ]
    for name, a, ta, b, tb in rows:
        lines.append(f"| {name} | {a} | {ta * 1e3:.3f} | {b} | {tb * 1e3:.3f} | {ta / tb:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "a", encoding="utf-8") as fh:
            fh.write("\n" + text)


if __name__ == "__main__":
    main()

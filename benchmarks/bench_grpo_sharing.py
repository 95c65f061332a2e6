"""GRPO step time with one policy forward per scene (rows of a group share it) against one per row.

The G rows of a group have the same observation; `TrajectoryGaussian(share_identical_rows=True)` runs the
model once per run of identical rows. This times the GRPO loop's own ``perf/*`` scalars both ways, side by
side (alternating runs), on the main job's scenes and stage-1 checkpoint.

Usage (after ``python examples/grpo_navsim.py``)::

    OMP_NUM_THREADS=1 python benchmarks/bench_grpo_sharing.py --steps 6 --rounds 2
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from explorevla_rl.policies import actor as actor_module
from explorevla_rl.training import builders
from explorevla_rl.training.config import small_cpu
from explorevla_rl.training.grpo import train_grpo

KEYS = ("perf/sample_s", "perf/env_s", "perf/update_s", "perf/scenes_per_s")


def run(share: bool, args: argparse.Namespace) -> dict[str, float]:
    """Mean per-step scalars (the first step left out) and the run's CPU seconds."""
    make = actor_module.make_trajectory_actor
    builders.build_actor = lambda model, config=None: make(
        model, share_identical_rows=share, noise=None if config is None else config.noise_model())
    config = small_cpu(scenes=args.scenes, stage1_checkpoint=args.stage1, out_dir=tempfile.mkdtemp(),
                       steps=args.steps, logger="none", progress=False, eval_every=0)
    start = time.process_time()
    history = train_grpo(config, eval_fn=lambda actor, cfg: {})["history"][1:]
    out = {key: statistics.mean(h[key] for h in history) for key in KEYS}
    out["cpu_s"] = time.process_time() - start
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default="runs/grpo_navsim/scenes")
    parser.add_argument("--stage1", default="runs/grpo_navsim/stage1")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    results: dict[bool, list[dict[str, float]]] = {False: [], True: []}
    for _ in range(args.rounds):
        for share in (False, True):
            results[share].append(run(share, args))
    print("| forward per | sample s | env s | update s | scenes / s | run CPU s |")
    print("|---|---|---|---|---|---|")
    for share, runs in results.items():
        mean = {key: statistics.mean(r[key] for r in runs) for key in (*KEYS, "cpu_s")}
        print(f"| {'scene (shared)' if share else 'row'} | {mean['perf/sample_s']:.3f} | "
              f"{mean['perf/env_s']:.3f} | {mean['perf/update_s']:.3f} | {mean['perf/scenes_per_s']:.2f} | "
              f"{mean['cpu_s']:.2f} |")
    ratio = (statistics.mean(r["perf/scenes_per_s"] for r in results[True])
             / statistics.mean(r["perf/scenes_per_s"] for r in results[False]))
    print(f"\nscenes/s ratio, shared / per row: {ratio:.2f}")


if __name__ == "__main__":
    main()

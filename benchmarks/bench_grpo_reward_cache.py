"""GRPO step time with the PDM reward scored from scenes prepared once against plain scorer calls.

`PDMReward` bound to the env's scene source (`SceneReplayEnv` binds it) prepares each training scene once
(metric context and reference rows, `PreparedSceneCache`) and scores only the step's proposals; unbound it
rebuilds every scene's context in every call. This times the GRPO loop's own ``perf/*`` scalars and the
reward's scoring time both ways, side by side (alternating runs), on the main job's scenes and stage 1.

Usage (after ``python examples/grpo_navsim.py``)::

    OMP_NUM_THREADS=1 python benchmarks/bench_grpo_reward_cache.py --steps 10 --rounds 2
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

from explorevla_rl.rewards.pdm import PDMReward
from explorevla_rl.training.config import small_cpu
from explorevla_rl.training.grpo import train_grpo

KEYS = ("perf/sample_s", "perf/env_s", "perf/update_s", "perf/scenes_per_s")
_BIND, _EVALUATE = PDMReward.bind_source, PDMReward.evaluate


def run(cached: bool, args: argparse.Namespace) -> dict[str, float]:
    """Mean per-step scalars (the first step left out) and the mean scoring seconds per step."""
    scoring = []

    def timed(self, td, scenes):
        start = time.perf_counter()
        out = _EVALUATE(self, td, scenes)
        scoring.append(time.perf_counter() - start)
        return out

    PDMReward.bind_source = _BIND if cached else (lambda self, source: None)
    PDMReward.evaluate = timed
    try:
        config = small_cpu(scenes=args.scenes, stage1_checkpoint=args.stage1, out_dir=tempfile.mkdtemp(),
                           steps=args.steps, logger="none", progress=False, eval_every=0)
        history = train_grpo(config, eval_fn=lambda actor, cfg: {})["history"][1:]
    finally:
        PDMReward.bind_source, PDMReward.evaluate = _BIND, _EVALUATE
    out = {key: statistics.mean(h[key] for h in history) for key in KEYS}
    out["score_s"] = statistics.mean(scoring[1:])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default="runs/grpo_navsim/scenes")
    parser.add_argument("--stage1", default="runs/grpo_navsim/stage1")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    results: dict[bool, list[dict[str, float]]] = {False: [], True: []}
    for _ in range(args.rounds):
        for cached in (False, True):
            results[cached].append(run(cached, args))
    print("| PDM reward | scoring s | sample s | env s | update s | scenes / s |")
    print("|---|---|---|---|---|---|")
    for cached, runs in results.items():
        mean = {key: statistics.mean(r[key] for r in runs) for key in (*KEYS, "score_s")}
        print(f"| {'prepared once' if cached else 'plain calls'} | {mean['score_s']:.4f} | "
              f"{mean['perf/sample_s']:.3f} | {mean['perf/env_s']:.3f} | {mean['perf/update_s']:.3f} | "
              f"{mean['perf/scenes_per_s']:.2f} |")
    ratio = (statistics.mean(r["score_s"] for r in results[False])
             / statistics.mean(r["score_s"] for r in results[True]))
    step = (statistics.mean(r["perf/scenes_per_s"] for r in results[True])
            / statistics.mean(r["perf/scenes_per_s"] for r in results[False]))
    print(f"\nscoring time ratio, plain / prepared: {ratio:.2f}; "
          f"scenes/s ratio, prepared / plain: {step:.2f}")


if __name__ == "__main__":
    main()

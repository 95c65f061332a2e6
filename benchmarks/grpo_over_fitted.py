"""What does RL add over a smooth stage 1? GRPO's residual head trained over stage 1's fitted plans.

The residual preset explores a step towards the plan's polynomial fit in time (`KinematicNoise
(smoothing_std=0.5)`), and the no-RL control (`policies.FittedPlanner`: every plan replaced by its fit)
gains part of what stage 2 gains. This script takes the fit out of RL's hands: the frozen planner is
the *fitted* stage 1, the head explores speed and direction only (the preset without the smoothing
step), and the result is scored against stage 1 and against the fitted stage 1 on a held-out dataset and
on the run's test split (record only), paired. The trained head lives in memory only (a checkpoint of it
would reload without the fit), so the scores are taken here.

Usage (the main job's run and a 960-scene held-out world):
    OMP_NUM_THREADS=1 python benchmarks/grpo_over_fitted.py --run runs/grpo_navsim --heldout runs/val2 \
        --out runs/over_fitted --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from grpo_heldout import heldout_scores  # this folder is on sys.path when the script runs

from explorevla_rl.eval.tables import paired_difference
from explorevla_rl.policies import FittedPlanner, ResidualPlanner, make_trajectory_actor
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scoring.scorer import PDMScorer
from explorevla_rl.training.builders import load_policy_model
from explorevla_rl.training.config import RESIDUAL_SETTINGS, small_cpu
from explorevla_rl.training.grpo import train_grpo


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a main-job run directory (scenes/, stage1/)")
    p.add_argument("--heldout", type=Path, required=True, help="a dataset none of whose scenes trained")
    p.add_argument("--out", type=Path, required=True, help="the GRPO runs go here")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--steps", type=int, default=None, help="GRPO steps (default: the preset's)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    settings = {k: v for k, v in RESIDUAL_SETTINGS["noise_settings"].items() if not k.startswith("smoothing")}
    sets = {"held-out": SceneDataset(args.heldout),
            "test split": SceneDataset(args.run / "scenes", split="test")}
    scorer = PDMScorer("v1")
    prepared = {name: scorer.prepare(ds.batch(list(range(len(ds))))) for name, ds in sets.items()}
    stage1 = load_policy_model(args.run / "stage1")
    fitted = FittedPlanner(load_policy_model(args.run / "stage1"))
    base = {name: (heldout_scores(stage1, ds, prepared[name], scorer)["score"],
                   heldout_scores(fitted, ds, prepared[name], scorer)["score"]) for name, ds in sets.items()}
    for name, (s1, fit) in base.items():
        change = paired_difference(fit, s1)
        print(f"{name}: stage 1 {100 * float(s1.mean()):.2f}, fitted (no RL) {100 * float(fit.mean()):.2f} "
              f"({100 * change['delta']:+.2f} +- {100 * change['se']:.2f})", flush=True)
    for seed in args.seeds:
        config = small_cpu(policy="residual", scenes=str(args.run / "scenes"),
                           stage1_checkpoint=str(args.run / "stage1"), out_dir=str(args.out / f"seed{seed}"),
                           seed=seed, logger="none", progress=False, eval_every=0, checkpoint_every=0,
                           noise_settings=settings,
                           **({} if args.steps is None else {"steps": args.steps}))
        noise = config.noise_model()
        torch.manual_seed(seed)  # the head's first layer is drawn here, before the run seeds itself
        head = ResidualPlanner(FittedPlanner(load_policy_model(args.run / "stage1")), noise)
        reference = make_trajectory_actor(head.planner, noise=noise).requires_grad_(False)
        start = time.perf_counter()
        train_grpo(config, actor=make_trajectory_actor(head, noise=noise), reference_actor=reference)
        wall_s = time.perf_counter() - start
        head.eval()
        for name, ds in sets.items():
            new = heldout_scores(head, ds, prepared[name], scorer)["score"]
            s1, fit = base[name]
            over_s1, over_fit = paired_difference(new, s1), paired_difference(new, fit)
            print(f"seed {seed} ({config.steps} steps, {wall_s:.0f} s), {name}: PDMS "
                  f"{100 * float(new.mean()):.2f}, over stage 1 {100 * over_s1['delta']:+.2f} +- "
                  f"{100 * over_s1['se']:.2f}, over the fitted stage 1 {100 * over_fit['delta']:+.2f} +- "
                  f"{100 * over_fit['se']:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""How much of the gap to stage 1's best of N do trained GRPO heads close, on any set of scenes?

The oracle: for each scene, stage 1's planner samples N trajectories with GRPO's exploration noise (the
``small_cpu`` preset's, with ``--set`` overrides) and the PDM scorer keeps the best (the main job's
"stage 1, best of 6" row). Each head's mean plan is scored on the same scenes; its share of the gap is
``(head - stage 1) / (best of N - stage 1)``. ``--from-scene K`` scores the whole split (so the sampling
draws are the main job's, scene for scene) and reports scenes K and after only: e.g. the 1,000 test scenes
of a world generated with ``--extra-test-scenes`` that follow the main job's 400. ``--mean-of-heads`` also
scores the plan averaged over all the heads (a seed ensemble): what it gains over the heads' own mean
score is the part of their shortfall that is their seeds' noise, which averaging weights could remove.
Each share comes with its 95 % interval over scenes (`explorevla_rl.eval.gap_share`: the scenes resampled,
every row of a scene together), and so does the heads' mean share: how far the drawn scenes alone could
move it.

Usage (the main job's run, five heads of `benchmarks/grpo_heldout.py`, the held-out world val2):
    OMP_NUM_THREADS=1 python benchmarks/oracle_gap.py --run runs/grpo_navsim --scenes runs/val2 \
        --split train --set '{"policy": "residual"}' --heads s0=runs/sm/sm0.5/seed0/checkpoints/last.pt ...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from grpo_heldout import named_checkpoint  # this folder is on sys.path when the script runs
from torch import nn

from explorevla_rl.eval.evaluate import evaluate
from explorevla_rl.eval.gap_share import gap_share
from explorevla_rl.eval.tables import paired_difference
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.training.builders import build_actor, load_policy_model
from explorevla_rl.training.config import small_cpu


class MeanOfPlanners(nn.Module):
    """A planner whose plan is the mean of several planners' plans (``loc`` and ``log_std`` averaged)."""

    def __init__(self, planners: list[nn.Module]) -> None:
        super().__init__()
        self.planners = nn.ModuleList(planners)

    def plan(self, image: torch.Tensor, state: torch.Tensor, command: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """Shapes: as each planner's: ... -> loc, log_std [N, P, 3]."""
        locs, log_stds = zip(*(planner.plan(image, state, command) for planner in self.planners))
        return torch.stack(locs).mean(0), torch.stack(log_stds).mean(0)


def interval_text(share: dict) -> str:
    """``"95 % interval over scenes: 31 % to 60 %"`` for a `gap_share` result."""
    return f"95 % interval over scenes: {100 * share['low']:.0f} % to {100 * share['high']:.0f} %"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a main-job run directory (scenes/, stage1/)")
    p.add_argument("--scenes", type=Path, required=True, help="the scenes to score")
    p.add_argument("--split", default="test", help="their split ('all': every split; default test)")
    p.add_argument("--heads", nargs="+", type=named_checkpoint, default=[], metavar="NAME=CHECKPOINT",
                   help="GRPO checkpoints whose mean plans are scored against the oracle")
    p.add_argument("--set", default='{"policy": "residual"}', help="GRPOConfig overrides (the noise)")
    p.add_argument("--best-of-n", type=int, default=6)
    p.add_argument("--seed", type=int, default=0, help="seed of the best-of-N draws")
    p.add_argument("--from-scene", type=int, default=0, help="report scenes from this index on")
    p.add_argument("--mean-of-heads", action="store_true",
                   help="also score the plan averaged over all --heads (a seed ensemble)")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    config = small_cpu(scenes=str(args.run / "scenes"), stage1_checkpoint=str(args.run / "stage1"),
                       out_dir=str(args.run / "oracle_gap"), **json.loads(args.set))
    scenes = SceneDataset(args.scenes, split=None if args.split == "all" else args.split)
    if not 0 <= args.from_scene < len(scenes):
        raise SystemExit(f"--from-scene {args.from_scene} is outside the {len(scenes)} scenes of "
                         f"{args.scenes}")
    kept = slice(args.from_scene, None)

    def scores(model: nn.Module, best_of_n: int | None) -> dict:
        return evaluate(build_actor(model, config), scenes, version=config.pdm_version, best_of_n=best_of_n,
                        seed=args.seed, return_trajectories=True)

    heads = dict(args.heads)
    if args.mean_of_heads and len(heads) < 2:
        raise SystemExit(f"--mean-of-heads averages two or more --heads, got {len(heads)}")
    stage1 = scores(load_policy_model(args.run / "stage1"), args.best_of_n)
    base, oracle = stage1["scene_scores"][kept], stage1["best_scene_scores"][kept]  # [N] each
    gap = float((oracle - base).mean())
    print(f"{len(base)} scenes of {args.scenes} ({args.split}, from scene {args.from_scene}); noise "
          f"{config.noise}: stage 1 {100 * float(base.mean()):.2f}, best of {args.best_of_n} "
          f"{100 * float(oracle.mean()):.2f}, gap {100 * gap:+.2f} (half: {50 * gap:+.2f})")
    rows = {"scenes": len(base), "stage1": float(base.mean()), "best_of_n": float(oracle.mean()), "heads": {}}

    def report(name: str, model: nn.Module) -> torch.Tensor:
        """Score ``model``'s mean plan, print and record its share of the gap; its scene scores [N]."""
        head = scores(model, None)["scene_scores"][kept]
        change = paired_difference(head, base)
        share = gap_share(head, base, oracle, seed=args.seed)
        rows["heads"][name] = {"score": float(head.mean()), "delta": change["delta"], "se": change["se"],
                               "share_of_gap": share["share"],
                               "share_interval": [share["low"], share["high"]]}
        print(f"{name}: {100 * float(head.mean()):.2f}, {100 * change['delta']:+.2f} +- "
              f"{100 * change['se']:.2f} over stage 1: {100 * share['share']:.0f} % of the gap "
              f"({interval_text(share)})", flush=True)
        return head

    models = {name: load_policy_model(checkpoint) for name, checkpoint in heads.items()}
    head_scores = [report(name, model) for name, model in models.items()]
    if head_scores:
        shares = [rows["heads"][name]["share_of_gap"] for name in heads]
        mean_share = gap_share(torch.stack(head_scores), base, oracle, seed=args.seed)
        rows["mean_share"] = {"share": mean_share["share"],
                              "interval": [mean_share["low"], mean_share["high"]]}
        print(f"mean share {100 * mean_share['share']:.0f} % (from {100 * min(shares):.0f} % to "
              f"{100 * max(shares):.0f} %; {interval_text(mean_share)})")
    if args.mean_of_heads:
        ensemble = MeanOfPlanners(list(models.values()))
        mean_plan = report("mean of the heads' plans", ensemble)
        over = paired_difference(mean_plan, torch.stack(head_scores).mean(0))
        rows["mean_of_heads_over_heads"] = {"delta": over["delta"], "se": over["se"]}
        print(f"mean of the heads' plans over the heads' mean score: {100 * over['delta']:+.2f} +- "
              f"{100 * over['se']:.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Where does stage 1 lose comfort? Its plans' failing comfort checks, and the same plans smoothed.

The stage-1 planner regresses each of its 8 poses on its own, so its plans carry pose-to-pose jitter the
logged expert does not have (often a last pose that falls short). This script scores every scene's
stage-1 mean plan with PDMS v1, counts which of NAVSIM's six comfort checks fail, and scores the same
plans replaced by their least-squares polynomial fit in time (`policies.functional.polynomial_fit_matrix`,
through the current pose, every axis; the step `KinematicNoise(smoothing_std > 0)` explores), paired
against the plan: no RL, only what a deterministic smoother would give.

Usage (the main job's run; ``--scenes`` another dataset, e.g. a held-out world):
    python benchmarks/stage1_smoothing.py --run runs/grpo_navsim [--scenes DIR] [--split train]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from explorevla_rl import schema
from explorevla_rl.envs.scene_replay import scene_observation
from explorevla_rl.eval.tables import paired_difference
from explorevla_rl.policies import functional as PF
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scoring.comfort import COMFORT_FLAG_NAMES
from explorevla_rl.scoring.scorer import PDMScorer
from explorevla_rl.training.builders import load_policy_model

SUBSCORES = ("nc", "dac", "ttc", "comfort", "ep", "score")


@torch.no_grad()
def stage1_plans(model: torch.nn.Module, scenes, *, batch_size: int = 100) -> torch.Tensor:
    """The planner's mean plan of every scene. Shapes: -> [N, P, 3] float64."""
    plans = []
    for start in range(0, scenes.batch_size[0], batch_size):
        obs = scene_observation(scenes[start:start + batch_size])
        loc, _ = model.plan(obs[schema.IMAGE_KEY], obs[schema.STATE_KEY], obs[schema.COMMAND_KEY])
        plans.append(loc.double())
    return torch.cat(plans)


def fitted(plans: torch.Tensor, degree: int) -> torch.Tensor:
    """Every axis of ``plans`` [N, P, 3] replaced by its degree-``degree`` polynomial fit in time."""
    fit = PF.pose_fit_matrix(plans.shape[-2], schema.POSE_INTERVAL_S, degree=degree).to(plans)  # [P, P]
    return fit @ plans  # [P, P] @ [N, P, 3] -> [N, P, 3]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a main-job run directory (scenes/, stage1/)")
    p.add_argument("--scenes", type=Path, default=None, help="scene dataset (default: the run's scenes/)")
    p.add_argument("--split", default="train", help="dataset split ('all': every scene)")
    p.add_argument("--degrees", type=int, nargs="+", default=[1, 2, 3, 4], help="polynomial fits to score")
    p.add_argument("--json", type=Path, default=None, help="write the numbers here too")
    args = p.parse_args(argv)
    split = None if args.split == "all" else args.split
    dataset = SceneDataset(args.scenes or args.run / "scenes", split=split)
    scenes = dataset.batch(list(range(len(dataset))))
    plans = stage1_plans(load_policy_model(args.run / "stage1").eval(), scenes)
    rows = {"stage 1 plan": plans, **{f"fit, degree {d}": fitted(plans, d) for d in args.degrees},
            "logged expert": scenes.expert_poses.double()}
    scorer = PDMScorer("v1", return_internals=True)
    out = scorer(scorer.prepare(scenes), torch.stack(list(rows.values()), dim=1))  # [N, rows]
    flags = out["comfort_flags"][:, 0]  # [N, 6] the plan's pass flags
    print(f"{len(dataset)} scenes; stage-1 plans failing comfort: {int((~flags.all(-1)).sum())}, by check: "
          + ", ".join(f"{n} {int((~flags[:, i]).sum())}" for i, n in enumerate(COMFORT_FLAG_NAMES)))
    print(f"{'plan':>16} " + " ".join(f"{k:>7}" for k in SUBSCORES) + "   paired PDMS change over the plan")
    table = {"scenes": len(dataset), "comfort_failures": {n: int((~flags[:, i]).sum())
                                                         for i, n in enumerate(COMFORT_FLAG_NAMES)}}
    for j, name in enumerate(rows):
        means = {k: 100 * float(out[k][:, j].double().mean()) for k in SUBSCORES}
        change = paired_difference(out["score"][:, j].double(), out["score"][:, 0].double())
        table[name] = {**means, "delta": 100 * change["delta"], "se": 100 * change["se"]}
        text = "" if j == 0 else f"   {100 * change['delta']:+.2f} +- {100 * change['se']:.2f}"
        print(f"{name:>16} " + " ".join(f"{means[k]:7.2f}" for k in SUBSCORES) + text)
    if args.json:
        args.json.write_text(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Where does stage 1 leave PDMS on the table? Its plans at constant direction offsets, per command.

The kinematic noise model (`explorevla_rl.policies.noise.KinematicNoise`) turns a plan by a smooth
direction offset (rad at the horizon, positive = to the left) and changes its speed by a smooth speed
offset. This script drives every scene's stage-1 mean plan at a few constant direction offsets (the
first direction coefficient; the others zero), scores each with PDMS v1 and prints the mean per driving
command: a menu of what one steering correction per command would gain, read without any RL.
A row whose best offset is not 0 is a bias of stage 1 that a policy reading the command can correct;
an asymmetric row (one side falls off much faster than the other) is where wide direction noise would
teach GRPO to keep away from a cliff rather than to follow the lane.

Usage (the main job's run; ``--scenes`` another dataset, e.g. a held-out world):
    python benchmarks/grpo_steering.py --run runs/grpo_navsim [--scenes DIR] [--split train]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from explorevla_rl import schema
from explorevla_rl.envs.scene_replay import scene_observation
from explorevla_rl.policies.noise import KinematicNoise
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scoring.scorer import PDMScorer
from explorevla_rl.training.builders import load_policy_model

DIRECTION_OFFSETS_RAD = (-0.08, -0.04, -0.02, -0.01, 0.0, 0.01, 0.02, 0.04, 0.08)


@torch.no_grad()
def steering_menu(model: torch.nn.Module, scenes, offsets_rad: torch.Tensor, *,
                  batch_size: int = 100) -> tuple[torch.Tensor, torch.Tensor]:
    """PDMS of each scene's plan at each direction offset, and the scenes' commands.

    Shapes: offsets_rad [O] -> pdms [N, O] (0..1), command int64 [N]
    """
    noise = KinematicNoise()  # coefficients: speed_0, speed_1, direction_0, direction_1
    scorer = PDMScorer("v1")
    pdms, commands = [], []
    for start in range(0, scenes.batch_size[0], batch_size):
        batch = scenes[start:start + batch_size]
        obs = scene_observation(batch)
        loc, _ = model.plan(obs[schema.IMAGE_KEY], obs[schema.STATE_KEY], obs[schema.COMMAND_KEY])
        b, o = loc.shape[0], offsets_rad.numel()
        coefficients = torch.zeros(b, o, noise.num_coefficients, dtype=torch.float64)
        coefficients[..., noise.degree] = offsets_rad.double()  # the first direction coefficient
        candidates = noise.perturb(loc[:, None].expand(b, o, -1, -1).double(), coefficients)  # [b, O, P, 3]
        pdms.append(scorer(scorer.prepare(batch), candidates)["score"].double())  # [b, O]
        commands.append(obs[schema.COMMAND_KEY])
    return torch.cat(pdms), torch.cat(commands)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a main-job run directory (scenes/, stage1/)")
    p.add_argument("--scenes", type=Path, default=None, help="scene dataset (default: the run's scenes/)")
    p.add_argument("--split", default="train", help="dataset split ('all': every scene)")
    p.add_argument("--offsets", type=float, nargs="+", default=list(DIRECTION_OFFSETS_RAD),
                   help="direction offsets, rad at the horizon (positive: left)")
    p.add_argument("--json", type=Path, default=None, help="write the table here too")
    args = p.parse_args(argv)
    split = None if args.split == "all" else args.split
    dataset = SceneDataset(args.scenes or args.run / "scenes", split=split)
    scenes = dataset.batch(list(range(len(dataset))))
    offsets = torch.tensor(args.offsets, dtype=torch.float64)
    pdms, commands = steering_menu(load_policy_model(args.run / "stage1").eval(), scenes, offsets)
    pdms = 100 * pdms
    rows = {"all": torch.ones_like(commands, dtype=torch.bool)}
    rows.update({schema.Command(int(c)).name.lower(): commands == c for c in commands.unique().tolist()})
    print(f"{len(dataset)} scenes; PDMS of the stage-1 plan turned by a constant direction offset (rad):")
    print(f"{'command':>10} {'scenes':>6} " + " ".join(f"{o:+7.2f}" for o in args.offsets) + "   best")
    table = {}
    for name, mask in rows.items():
        means = pdms[mask].mean(0)  # [O]
        table[name] = {"scenes": int(mask.sum()), "pdms": means.tolist()}
        best, zero = int(means.argmax()), int(offsets.abs().argmin())
        print(f"{name:>10} {int(mask.sum()):>6} " + " ".join(f"{m:7.2f}" for m in means.tolist())
              + f"   {args.offsets[best]:+.2f} ({means[best] - means[zero]:+.2f})")
    if args.json is not None:
        args.json.write_text(json.dumps({"offsets_rad": args.offsets, "rows": table}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

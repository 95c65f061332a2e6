"""Where does a planner leave PDMS on the table? Its plans at constant direction or speed offsets.

The kinematic noise model (`explorevla_rl.policies.noise.KinematicNoise`) turns a plan by a smooth
direction offset (rad at the horizon, positive = to the left) and changes its speed by a smooth speed
offset (m/s at the horizon, positive = faster). This script drives every scene's mean plan at a few
constant offsets of one axis (its first coefficient; the others zero), scores each with PDMS v1 and
prints the mean per driving command: a menu of what one correction per command would gain, read
without any RL. A row whose best offset is not 0 is a bias that a policy reading the command can
correct; an asymmetric row (one side falls off much faster than the other) is where wide noise would
teach GRPO to keep away from a cliff rather than to follow the lane. Run on a trained GRPO head
(``--checkpoint``), a best offset of 0 says the head has taken up every correction of that kind.

Usage (the main job's run; ``--scenes`` another dataset, e.g. a held-out world):
    python benchmarks/grpo_steering.py --run runs/grpo_navsim [--scenes DIR] [--split train] \
        [--axis speed] [--checkpoint runs/grpo_navsim/grpo/checkpoints/last.pt]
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

#: each axis's default offsets: rad at the horizon (direction), m/s at the horizon (speed)
DEFAULT_OFFSETS = {"direction": (-0.08, -0.04, -0.02, -0.01, 0.0, 0.01, 0.02, 0.04, 0.08),
                   "speed": (-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0)}


def offset_plans(loc: torch.Tensor, offsets: torch.Tensor, *, axis: str = "direction") -> torch.Tensor:
    """The plans ``loc`` driven at constant offsets of one kinematic axis (its first coefficient, the
    others zero): ``axis`` "direction" in rad at the horizon (positive: left), "speed" in m/s at the
    horizon (positive: faster).

    Shapes: loc [b, P, 3], offsets [O] (the same for every plan) or [b, O] -> [b, O, P, 3] float64
    """
    if axis not in DEFAULT_OFFSETS:
        raise ValueError(f"axis must be one of {sorted(DEFAULT_OFFSETS)}, got {axis!r}")
    noise = KinematicNoise()  # coefficients: speed_0, speed_1, direction_0, direction_1
    b = loc.shape[0]
    offsets = offsets.double().expand(b, offsets.shape[-1])  # [b, O]
    coefficients = offsets.new_zeros(*offsets.shape, noise.num_coefficients)  # [b, O, K]
    coefficients[..., 0 if axis == "speed" else noise.degree] = offsets
    return noise.perturb(loc[:, None].double().expand(-1, offsets.shape[1], -1, -1), coefficients)


@torch.no_grad()
def steering_menu(model: torch.nn.Module, scenes, offsets: torch.Tensor, *, axis: str = "direction",
                  batch_size: int = 100) -> tuple[torch.Tensor, torch.Tensor]:
    """PDMS of each scene's plan at each offset of ``axis`` ("direction" or "speed"), and the commands.

    Shapes: offsets [O] -> pdms [N, O] (0..1), command int64 [N]
    """
    scorer = PDMScorer("v1")
    pdms, commands = [], []
    for start in range(0, scenes.batch_size[0], batch_size):
        batch = scenes[start:start + batch_size]
        obs = scene_observation(batch)
        loc, _ = model.plan(obs[schema.IMAGE_KEY], obs[schema.STATE_KEY], obs[schema.COMMAND_KEY])
        candidates = offset_plans(loc, offsets, axis=axis)  # [b, O, P, 3]
        pdms.append(scorer(scorer.prepare(batch), candidates)["score"].double())  # [b, O]
        commands.append(obs[schema.COMMAND_KEY])
    return torch.cat(pdms), torch.cat(commands)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a main-job run directory (scenes/, stage1/)")
    p.add_argument("--scenes", type=Path, default=None, help="scene dataset (default: the run's scenes/)")
    p.add_argument("--split", default="train", help="dataset split ('all': every scene)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="the planner to read (default: the run's stage1/; a GRPO checkpoint for a head)")
    p.add_argument("--axis", choices=sorted(DEFAULT_OFFSETS), default="direction",
                   help="which offset: direction (rad at the horizon, positive: left) or speed (m/s at "
                        "the horizon, positive: faster)")
    p.add_argument("--offsets", type=float, nargs="+", default=None,
                   help="the offsets, in the axis's unit (default: DEFAULT_OFFSETS[axis])")
    p.add_argument("--json", type=Path, default=None, help="write the table here too")
    args = p.parse_args(argv)
    split = None if args.split == "all" else args.split
    dataset = SceneDataset(args.scenes or args.run / "scenes", split=split)
    scenes = dataset.batch(list(range(len(dataset))))
    if args.offsets is None:
        args.offsets = list(DEFAULT_OFFSETS[args.axis])
    offsets = torch.tensor(args.offsets, dtype=torch.float64)
    model = load_policy_model(args.checkpoint or args.run / "stage1").eval()
    pdms, commands = steering_menu(model, scenes, offsets, axis=args.axis)
    pdms = 100 * pdms
    rows = {"all": torch.ones_like(commands, dtype=torch.bool)}
    rows.update({schema.Command(int(c)).name.lower(): commands == c for c in commands.unique().tolist()})
    unit = "rad" if args.axis == "direction" else "m/s"
    print(f"{len(dataset)} scenes; PDMS of the plan at a constant {args.axis} offset ({unit}):")
    print(f"{'command':>10} {'scenes':>6} " + " ".join(f"{o:+7.2f}" for o in args.offsets) + "   best")
    table = {}
    for name, mask in rows.items():
        means = pdms[mask].mean(0)  # [O]
        table[name] = {"scenes": int(mask.sum()), "pdms": means.tolist()}
        best, zero = int(means.argmax()), int(offsets.abs().argmin())
        print(f"{name:>10} {int(mask.sum()):>6} " + " ".join(f"{m:7.2f}" for m in means.tolist())
              + f"   {args.offsets[best]:+.2f} ({means[best] - means[zero]:+.2f})")
    if args.json is not None:
        args.json.write_text(json.dumps({"axis": args.axis, "unit": unit, "offsets": args.offsets,
                                         "rows": table}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

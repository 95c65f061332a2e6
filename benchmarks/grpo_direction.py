"""Which way does a GRPO step push the plan, and which way would raise the expected PDMS?

For a policy ``a = loc + B(loc) (std * eps)`` the policy-gradient of ``E[A log pi]`` with respect to the
mean's coefficient ``k`` is ``E[A eps_k] / std_k``. With ``A = R - mean_g R`` (no scaling) this is, by
Stein's lemma, the gradient of the expected reward itself: the direction that raises the mean PDMS. With
GRPO's group scaling (``A = (R - mean_g R) / std_g R``) every group weighs the same whatever the spread
of its rewards, so a direction that wins many groups by a little (more ego progress) can outvote one that
wins fewer groups by a lot (no time-to-collision failure) and the step can point against the expected
reward. This script measures both on the training scenes of a run, from its stage 1, with the preset's
noise model, sampling ``--repeats`` groups of ``G`` per scene (no training happens):

    OMP_NUM_THREADS=1 python benchmarks/grpo_direction.py --run runs/grpo_navsim

It prints, per advantage scale (`explorevla_rl.losses.functional.group_advantages`), ``E[A eps_k]`` for
every noise coefficient with its standard error over scenes, and the share of groups in which a faster
sample tends to rank higher.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from explorevla_rl import schema
from explorevla_rl.envs.scene_replay import scene_observation
from explorevla_rl.losses.functional import ADVANTAGE_SCALES, group_advantages
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scoring.scorer import PDMScorer
from explorevla_rl.training.builders import load_policy_model
from explorevla_rl.training.config import small_cpu


@torch.no_grad()
def sample_groups(run: Path, *, group_size: int, repeats: int, seed: int,
                  batch_size: int = 100) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
    """Unit noise and PDMS of ``repeats`` groups per training scene.

    Shapes: -> eps [S, G, K] (S = scenes x repeats), pdms [S, G]; the coefficient names [K]
    """
    model = load_policy_model(run / "stage1").eval()
    noise = small_cpu(scenes=str(run / "scenes")).noise_model()
    dataset = SceneDataset(run / "scenes", split="train")
    scenes = dataset.batch(list(range(len(dataset))))
    scorer = PDMScorer("v1")
    generator = torch.Generator().manual_seed(seed)
    eps_all, pdms_all = [], []
    for start in range(0, len(dataset), batch_size):
        batch = scenes[start:start + batch_size]
        obs = scene_observation(batch)
        loc, log_std = model.plan(obs[schema.IMAGE_KEY], obs[schema.STATE_KEY], obs[schema.COMMAND_KEY])
        loc = loc.double()
        std = noise.std(loc, log_std.double().exp())  # [b, K]
        prepared = scorer.prepare(batch)
        for _ in range(repeats):
            eps = torch.randn(loc.shape[0], group_size, noise.num_coefficients, generator=generator,
                              dtype=torch.float64)  # [b, G, K]
            action = noise.perturb(loc[:, None].expand(-1, group_size, -1, -1), std[:, None] * eps)
            eps_all.append(eps)
            pdms_all.append(scorer(prepared, action)["score"].double())  # [b, G]
    if noise.name == "kinematic":
        kinds = ("speed", "direction") if noise.explore_direction else ("speed",)
        names = [f"{kind}_{j}" for kind in kinds for j in range(noise.degree)]
    else:
        names = [f"c{k}" for k in range(noise.num_coefficients)]
    return torch.cat(eps_all), torch.cat(pdms_all), names


def directions(eps: torch.Tensor, pdms: torch.Tensor) -> dict[str, dict[str, list[float]]]:
    """``E[A eps_k]`` and its standard error over groups, per advantage scale. Shapes: -> [K] lists."""
    S, G, _ = eps.shape
    group_ids = torch.arange(S).repeat_interleave(G)  # [S * G], adjacent rows share a group
    out = {}
    for scale in ADVANTAGE_SCALES:
        advantage = group_advantages(pdms.reshape(-1), group_ids, scale=scale).advantage.view(S, G)
        per_group = (advantage[..., None] * eps).mean(1)  # [S, K]
        out[scale] = {"mean": per_group.mean(0).tolist(),
                      "se": (per_group.std(0) / math.sqrt(S)).tolist()}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a main-job run directory (scenes/, stage1/)")
    p.add_argument("--group-size", type=int, default=8)
    p.add_argument("--repeats", type=int, default=4, help="groups drawn per training scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    eps, pdms, names = sample_groups(args.run, group_size=args.group_size, repeats=args.repeats,
                                     seed=args.seed)
    result = {"groups": eps.shape[0], "group_size": args.group_size, "coefficients": names,
              "directions": directions(eps, pdms)}
    centered = pdms - pdms.mean(1, keepdim=True)
    slope = (centered * eps[..., 0]).mean(1)  # [S]: > 0 where faster samples of the group scored higher
    result["groups_faster_ranks_higher"] = int((slope > 1e-9).sum())
    result["groups_slower_ranks_higher"] = int((slope < -1e-9).sum())
    result["groups_flat"] = int((slope.abs() <= 1e-9).sum())
    result["mean_slope_where_higher_wins"] = float(slope[slope > 1e-9].mean())
    result["mean_slope_where_lower_wins"] = float(slope[slope < -1e-9].mean())
    print(f"{eps.shape[0]} groups of {args.group_size} (training scenes x {args.repeats}); "
          f"E[A eps_k] +- SE per advantage scale:")
    for scale, row in result["directions"].items():
        cells = "  ".join(f"{n} {m:+.4f} +- {s:.4f}" for n, m, s in zip(names, row["mean"], row["se"]))
        print(f"  {scale:6s} {cells}")
    print(f"first coefficient: higher samples rank higher in {result['groups_faster_ranks_higher']} groups, "
          f"lower in {result['groups_slower_ranks_higher']}, no difference in {result['groups_flat']}; "
          f"E[(R - mean) eps_0] in those groups {result['mean_slope_where_higher_wins']:+.4f} / "
          f"{result['mean_slope_where_lower_wins']:+.4f}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

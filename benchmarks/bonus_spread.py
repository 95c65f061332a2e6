"""What does GRPO see of the exploration bonus? Its spread between a scene's candidates, beside the PDMS's.

GRPO's advantage compares the G candidates of one scene, so a reward term teaches only through how it
differs between them. The safety-gated reward ``R = PDMS + lambda * b if PDMS > delta else PDMS`` differs
between candidates in two ways: through the bonus's own differences (what the world model is unsure of
for one trajectory and not another), and through the gate, which adds the scene's whole bonus level to
the candidates above the threshold and nothing to the others. This script samples GRPO's first batches
from stage 1 (the configured policy and noise, before any update) on training scenes and prints, per
bonus signal:

* the share of candidates whose gate is open, and of bonuses clamped at 0 or 1 by the normalizer;
* the mean within-group std of the bonus ``b`` itself (its differences, in reward units before lambda);
* the mean within-group std of the bonus's contribution ``lambda * b`` where the gate is open: the
  differences plus the gate's step;
* the mean within-group std of the PDMS, for scale.

If ``lambda * std(b)`` is small beside the contribution's std, what the bonus adds to the advantage is the
gate's step, and ``GroupMean(bonus)`` (`benchmarks/grpo_heldout.py --bonus-group-mean`) trains alike.

Usage (the main job's run; ``--stage1`` another stage-1 checkpoint over the same scenes):
    OMP_NUM_THREADS=1 python benchmarks/bonus_spread.py --run runs/grpo_navsim [--batches 6] \
        [--signals entropy entropy_gain] [--set '{"policy": "residual"}']
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from explorevla_rl import schema
from explorevla_rl.choices import BONUS_SIGNALS
from explorevla_rl.training import builders
from explorevla_rl.training.config import small_cpu


@torch.no_grad()
def bonus_spread(config, *, batches: int, seed: int = 0) -> dict[str, float]:
    """The statistics of the module docstring over ``batches`` collected batches of ``config``."""
    device = torch.device("cpu")
    model, normalizer = builders.build_model(config, device)
    env = builders.build_env(config, None, builders.build_reward(config, model, normalizer), device)
    actor = builders.build_actor(model, config)
    keys = ("pdms", schema.BONUS_TERM, schema.GATE_OPEN_TERM, schema.BONUS_CONTRIBUTION_TERM)
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
    for batch in range(batches):
        env.set_seed(seed + 1000 * batch)
        torch.manual_seed(seed + batch)
        terms = env.step(actor(env.reset()))[schema.REWARD_TERMS_KEY]
        for k in keys:
            parts[k].append(terms[k].double())
    g = config.group_size
    pdms, bonus, gate, contribution = (torch.cat(parts[k]).view(-1, g) for k in keys)  # each [B, G]
    return {"candidates": pdms.numel(), "gate_open": float(gate.mean()),
            "bonus_at_0": float((bonus <= 1e-6).double().mean()),
            "bonus_at_1": float((bonus >= 1 - 1e-6).double().mean()), "bonus_mean": float(bonus.mean()),
            "bonus_std_in_group": float(bonus.std(1).mean()),
            "weighted_bonus_std_in_group": float(config.bonus_weight * bonus.std(1).mean()),
            "contribution_std_in_group": float(contribution.std(1).mean()),
            "pdms_std_in_group": float(pdms.std(1).mean()), "normalizer": repr(normalizer)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a main-job run directory (scenes/, stage1/)")
    p.add_argument("--stage1", type=Path, default=None, help="the stage-1 checkpoint (default: RUN/stage1)")
    p.add_argument("--signals", nargs="+", choices=BONUS_SIGNALS, default=list(BONUS_SIGNALS))
    p.add_argument("--batches", type=int, default=6, help="collected batches (of the preset's size)")
    p.add_argument("--set", default='{"policy": "residual"}', help="GRPOConfig overrides as a JSON object")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    rows = {}
    for signal in args.signals:
        stage1 = args.stage1 or args.run / "stage1"
        config = small_cpu(scenes=str(args.run / "scenes"), stage1_checkpoint=str(stage1),
                           out_dir=str(args.run / "bonus_spread"), logger="none", progress=False,
                           **(json.loads(args.set) | {"bonus_signal": signal}))
        row = rows[signal] = bonus_spread(config, batches=args.batches)
        print(f"{signal} ({row['candidates']} candidates, {row['normalizer']}): gate open "
              f"{100 * row['gate_open']:.0f} %, bonus mean {row['bonus_mean']:.3f} (at 0: "
              f"{100 * row['bonus_at_0']:.0f} %, at 1: {100 * row['bonus_at_1']:.0f} %); within a group, "
              f"std of lambda * b {row['weighted_bonus_std_in_group']:.4f}, of the gated contribution "
              f"{row['contribution_std_in_group']:.4f}, of the PDMS {row['pdms_std_in_group']:.4f}",
              flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""How well does `AgentPerception` read the agents ahead from the frames? R^2 on held-out scenes, per setting.

For each setting (frames read, what the first convolution sees, how many labelled scenes it learns
from), `train_agent_perception` on the training split of ``--scenes`` plus the first N scenes of
``--extra-scenes`` (more labelled scenes of the same world, another dataset seed), then the R^2 of each
agent feature on every scene of ``--heldout`` (never trained on). One table row per setting; the
training time is the process's wall time on one torch thread.

Usage (the main job's world generated with --past-frames 3, val2 and 4,000 more labelled scenes, all with
four frames):
    explorevla-rl scenes generate --out runs/scenes4 --num-scenes 200 --extra-train-scenes 640 \\
        --extra-test-scenes 360 --seed 0 --past-frames 3
    explorevla-rl scenes generate --out runs/val2_4 --num-scenes 960 --seed 21 --test-fraction 0 \\
        --past-frames 3
    explorevla-rl scenes generate --out runs/percep4k --num-scenes 4000 --seed 101 --test-fraction 0 \\
        --past-frames 3
    OMP_NUM_THREADS=1 python benchmarks/perception_readout.py --scenes runs/scenes4 --heldout runs/val2_4 \\
        --extra-scenes runs/percep4k --settings 2:frames:0 4:frames:0 4:differences:0 2:differences:4000 \\
        4:frames:4000 4:differences:4000
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from explorevla_rl import schema
from explorevla_rl.choices import PERCEPTION_INPUTS
from explorevla_rl.training.perception import (
    PerceptionInputs,
    dataset_perception_inputs,
    perception_quality,
    train_agent_perception,
)


def setting(text: str) -> tuple[int, str, int]:
    """``FRAMES:INPUTS:EXTRA`` (e.g. ``4:differences:4000``) -> (frames, inputs, extra scenes)."""
    try:
        frames, inputs, extra = text.split(":")
        value = int(frames), inputs, int(extra)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not FRAMES:INPUTS:EXTRA, e.g. 4:differences:4000") \
            from None
    if value[1] not in PERCEPTION_INPUTS:
        raise argparse.ArgumentTypeError(f"{text!r}: INPUTS must be one of {PERCEPTION_INPUTS}")
    return value


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=Path, required=True, help="the training world (its train split is used)")
    p.add_argument("--heldout", type=Path, required=True, help="scored on every split, never trained on")
    p.add_argument("--extra-scenes", type=Path, default=None, help="more labelled scenes (another seed)")
    p.add_argument("--settings", type=setting, nargs="+", required=True, metavar="FRAMES:INPUTS:EXTRA")
    p.add_argument("--epochs", type=int, default=None, help="default: train_agent_perception's")
    p.add_argument("--lr", type=float, default=None, help="default: train_agent_perception's")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    own = dataset_perception_inputs(args.scenes, "train")
    heldout = dataset_perception_inputs(args.heldout, None)
    most = max(extra for _, _, extra in args.settings)
    more = dataset_perception_inputs(args.extra_scenes, None) if most else None
    if more is not None and more.image.shape[0] < most:
        raise SystemExit(f"--extra-scenes {args.extra_scenes} holds {more.image.shape[0]} scenes, a setting "
                         f"asks for {most}")
    optim = {k: v for k, v in (("epochs", args.epochs), ("learning_rate", args.lr)) if v is not None}
    short = {"agent_": "a", "_closing_speed_mps": " closing", "_distance_m": " distance"}
    names = []
    for name in schema.PRIVILEGED_AGENT_FEATURES:
        for old, new in short.items():
            name = name.replace(old, new)
        names.append(name)
    print(f"| frames | inputs | training scenes | {' | '.join(names)} | train s |")
    print("|---|---|---|" + "---|" * (len(names) + 1))
    for frames, inputs, extra in args.settings:
        parts = [own] if extra == 0 else [own, PerceptionInputs(*(f[:extra] for f in more))]
        data = PerceptionInputs.cat(parts)
        start = time.perf_counter()
        net = train_agent_perception(data, frames=frames, inputs=inputs, seed=args.seed, **optim)
        took = time.perf_counter() - start
        r2 = perception_quality(net, heldout)
        cells = " | ".join(f"{r2['r2_' + n]:.2f}" for n in schema.PRIVILEGED_AGENT_FEATURES)
        print(f"| {frames} | {inputs} | {data.image.shape[0]} | {cells} | {took:.0f} |", flush=True)


if __name__ == "__main__":
    main()

"""Does GRPO improve the plan on scenes it never saw? Train seeds, then a paired held-out comparison.

For each GRPO seed: `train_grpo` from the run's stage 1 with the ``small_cpu`` preset and ``--set``
overrides, then the mean trajectory of stage 1 and of the final stage 2 scored with PDMS v1 on every
scene of a held-out dataset (all of its splits; generate it from another dataset seed than the training
world). The comparison is paired: the same scenes, the per-scene difference, and the standard error of
its mean, so a gain smaller than about two standard errors is noise. ``--zero-reward`` is the control
that trains with every reward 0: only the anchors (KL, hold, behaviour cloning) move the policy.
``--bonus-group-mean`` is the control of the bonus's content: the safety-gated reward with each
candidate's bonus replaced by its group's mean (`explorevla_rl.rewards.GroupMean`), so the scene's bonus
level and the gate's step stay and the differences between a scene's trajectories go. The
run's own test split is scored too, for the record (never choose a setting on it).

Usage (the main job's run and a 960-scene held-out world):
    explorevla-rl scenes generate --out runs/heldout --num-scenes 960 --seed 21
    OMP_NUM_THREADS=1 python benchmarks/grpo_heldout.py --run runs/grpo_navsim --heldout runs/heldout \
        --seeds 0 1 2 3 4 --name defaults --out runs/heldout_results
    ... --set '{"noise": "per_pose", "learning_rate": 1e-5}' --steps 30 --name per_pose

``--evaluate NAME=CHECKPOINT ...`` scores trained checkpoints instead of training (paired against the
run's stage 1, as above, or with ``--against CHECKPOINT`` against another head: two rewards' heads of
one seed, scene by scene), e.g. on the run's own test split (``--heldout runs/grpo_navsim/scenes
--heldout-split test``).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import time
from pathlib import Path
from typing import Any

import torch

from explorevla_rl import schema
from explorevla_rl.envs.scene_replay import scene_observation
from explorevla_rl.eval.evaluate import as_policy, planned_batches
from explorevla_rl.eval.tables import paired_difference
from explorevla_rl.rewards import GroupMean, PDMReward, RewardModule, SafetyGatedReward
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scoring.scorer import PDMScorer
from explorevla_rl.training.builders import frozen_stage1_bonus, load_policy_model
from explorevla_rl.training.config import small_cpu
from explorevla_rl.training.grpo import train_grpo

SUBSCORES = ("score", "nc", "dac", "ttc", "comfort", "ep")


def heldout_scores(checkpoint: Path | torch.nn.Module, scenes, prepared,
                   scorer: PDMScorer) -> dict[str, torch.Tensor]:
    """Per-scene PDMS and sub-scores ``[N]`` of the mean trajectory of a checkpoint (a path) or of a planner
    already in memory."""
    model = checkpoint if isinstance(checkpoint, torch.nn.Module) else load_policy_model(checkpoint)
    policy = as_policy(model)
    plan = torch.cat([p for _, _, p in planned_batches(policy, scenes, batch_size=64)])  # [N, P, 3]
    out = scorer(prepared, plan[:, None].double())  # [N, 1]
    return {k: out[k][:, 0].double() for k in SUBSCORES}


def paired(new: dict[str, torch.Tensor], base: dict[str, torch.Tensor],
           commands: torch.Tensor | None = None) -> dict[str, Any]:
    """Sub-score means of ``new`` and its paired PDMS change over ``base`` (`paired_difference`); with
    ``commands`` ``[N]`` also the mean change per driving command (``by_command``)."""
    change = paired_difference(new["score"], base["score"])  # [N] each
    row: dict[str, Any] = {**{k: float(new[k].mean()) for k in SUBSCORES},
                           **{k: change[k] for k in ("delta", "se", "better", "worse")}}
    if commands is not None:
        row["by_command"] = {schema.Command(int(c)).name.lower(): {
            "scenes": int((commands == c).sum()),
            "delta": float((new["score"] - base["score"])[commands == c].mean())}
            for c in commands.unique().tolist()}
    return row


def command_text(row: dict[str, Any]) -> str:
    """``"; by command: left +6.3 (133), ..."`` from a `paired` row, or ``""`` without ``by_command``."""
    by_command = row.get("by_command", {})
    parts = [f"{name} {100 * v['delta']:+.2f} ({v['scenes']})" for name, v in by_command.items()]
    return f"; by command: {', '.join(parts)}" if parts else ""


def merge_results(path: Path, entries: dict[str, Any]) -> None:
    """Add ``entries`` to the JSON object at ``path``: read, update and replace it under a lock, so that
    runs sharing one ``--out`` (e.g. seeds in parallel processes) keep each other's entries."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        results = json.loads(path.read_text()) if path.is_file() else {}
        results.update(entries)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(results, indent=1))
        os.replace(tmp, path)  # a reader never sees half a file


def named_checkpoint(spec: str) -> tuple[str, Path]:
    """``"NAME=CHECKPOINT"`` -> ``(NAME, Path(CHECKPOINT))``: an argparse ``type`` for named checkpoints.

    >>> named_checkpoint("s0=runs/s0/checkpoints/last.pt")
    ('s0', PosixPath('runs/s0/checkpoints/last.pt'))
    """
    name, sep, checkpoint = spec.partition("=")
    if not sep or not name or not checkpoint:
        raise argparse.ArgumentTypeError(f"takes NAME=CHECKPOINT (e.g. s0=runs/s0/checkpoints/last.pt), "
                                         f"got {spec!r}")
    return name, Path(checkpoint)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a main-job run directory (scenes/, stage1/)")
    p.add_argument("--heldout", type=Path, required=True, help="a dataset none of whose scenes trained")
    p.add_argument("--out", type=Path, required=True, help="GRPO runs and results.json go here")
    p.add_argument("--name", default=None, help="the configuration's name (a folder under --out)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=None, help="GRPO steps (default: the preset's)")
    p.add_argument("--set", default="{}", help="GRPOConfig overrides as a JSON object")
    p.add_argument("--zero-reward", action="store_true", help="the control: every reward 0")
    p.add_argument("--bonus-group-mean", action="store_true",
                   help="the bonus's control: the gated reward with each bonus replaced by its group's mean")
    p.add_argument("--heldout-split", default=None, help="score one split of --heldout (default: all)")
    p.add_argument("--by-command", action="store_true",
                   help="also print the paired change per driving command (left / straight / right)")
    p.add_argument("--evaluate", nargs="+", type=named_checkpoint, default=None, metavar="NAME=CHECKPOINT",
                   help="score these GRPO checkpoints against stage 1 instead of training")
    p.add_argument("--against", type=Path, default=None, metavar="CHECKPOINT",
                   help="with --evaluate: pair each checkpoint against this one instead of stage 1")
    args = p.parse_args(argv)
    if args.name is None and args.evaluate is None:
        p.error("--name is needed to train (or give --evaluate NAME=CHECKPOINT ...)")
    if args.against is not None and args.evaluate is None:
        p.error("--against pairs the --evaluate checkpoints against another; give --evaluate too")
    torch.set_num_threads(1)
    overrides = json.loads(args.set)
    if args.steps is not None:
        overrides["steps"] = args.steps
    heldout = SceneDataset(args.heldout, split=args.heldout_split)
    scenes = heldout.batch(list(range(len(heldout))))
    scorer = PDMScorer("v1")
    prepared = scorer.prepare(scenes)
    base = heldout_scores(args.run / "stage1", heldout, prepared, scorer)
    commands = scene_observation(scenes)[schema.COMMAND_KEY] if args.by_command else None  # [N]
    results_path = args.out / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    results["stage1"] = {k: float(v.mean()) for k, v in base.items()}
    print(f"stage 1: held-out PDMS {100 * results['stage1']['score']:.2f} on {len(heldout)} scenes",
          flush=True)
    reference, reference_name = base, "stage 1"
    if args.against is not None:
        reference, reference_name = heldout_scores(args.against, heldout, prepared, scorer), str(args.against)
        print(f"{reference_name}: held-out PDMS {100 * float(reference['score'].mean()):.2f}", flush=True)
    for name, checkpoint in args.evaluate or ():
        row = paired(heldout_scores(checkpoint, heldout, prepared, scorer), reference, commands)
        changes = " / ".join(f"{k} {100 * (row[k] - float(reference[k].mean())):+.1f}" for k in SUBSCORES[1:])
        print(f"{name}: held-out PDMS {100 * row['score']:.2f}, paired delta over {reference_name} "
              f"{100 * row['delta']:+.2f} +- "
              f"{100 * row['se']:.2f} (better {row['better']}, worse {row['worse']}; {changes})"
              f"{command_text(row)}", flush=True)
    if args.evaluate:
        return 0
    for seed in args.seeds:
        out_dir = args.out / args.name / f"seed{seed}"
        values = dict(scenes=str(args.run / "scenes"), stage1_checkpoint=str(args.run / "stage1"),
                      out_dir=str(out_dir), seed=seed, logger="none", progress=False, eval_every=0,
                      checkpoint_every=0, resume=True)
        config = small_cpu(**(values | overrides))  # --set may name other training scenes too
        start = time.perf_counter()
        # the loop's own evaluation scores the run's test split before and after (the record)
        # the control (as examples/ablate_rewards.py's): the PDM reward weighted 0, every advantage 0
        control = RewardModule([PDMReward(config.pdm_version)], weights=[0.0]) if args.zero_reward else None
        if args.bonus_group_mean:
            if config.reward != "safety_gated" or config.reward_terms:
                raise SystemExit(f"--bonus-group-mean replaces the bonus of reward='safety_gated', got "
                                 f"reward={config.reward!r}, reward_terms={config.reward_terms}")
            gated = SafetyGatedReward(quality=PDMReward(config.pdm_version),
                                      bonus=GroupMean(frozen_stage1_bonus(config)),
                                      delta=config.safety_delta, weight=config.bonus_weight)
            control = RewardModule([gated])
        summary = train_grpo(config, reward=control)
        wall_s = time.perf_counter() - start
        row = paired(heldout_scores(Path(summary["checkpoint"]), heldout, prepared, scorer), base, commands)
        evals = summary["evals"]  # the run's test split, step 0 (stage 1) and the last step
        row.update(seed=seed, steps=config.steps, wall_s=wall_s, test_pdms_stage1=evals["0"]["pdms"],
                   test_pdms=evals[str(config.steps)]["pdms"],
                   kl_ref=summary["history"][-1].get("policy/kl_ref"))
        results[f"{args.name}/seed{seed}"] = row
        merge_results(results_path, {"stage1": results["stage1"], f"{args.name}/seed{seed}": row})
        print(f"{args.name} seed {seed} ({config.steps} steps, {wall_s:.0f} s): held-out PDMS "
              f"{100 * row['score']:.2f}, paired delta {100 * row['delta']:+.2f} +- {100 * row['se']:.2f} "
              f"(better {row['better']}, worse {row['worse']}); test {100 * row['test_pdms']:.2f}"
              f"{command_text(row)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

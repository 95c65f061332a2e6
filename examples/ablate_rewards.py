"""Reward ablations on the synthetic world: the structure of the paper's Table 5 and Table 6.

Table 5 compares the stage-1 policy with GRPO under three rewards: PDMS alone, the exploration bonus
alone, and both (the safety-gated reward). A control row trains with every reward set to 0: the
advantages vanish and only the anchors (behaviour cloning, KL, hold) move the policy, so it separates
what the reward teaches from what the anchors do. Table 6 sweeps the safety threshold delta of the gated
reward over 0, 0.3, 0.6 and 0.9. ``--gain-row`` adds a Table 5 row whose bonus is the entropy gain over
the model's own plan instead of the paper's plain entropy (``GRPOConfig.bonus_signal``). Every GRPO row
starts from the same stage-1 checkpoint and is evaluated on the test split (mean trajectory); with
several ``--seeds`` each cell is the mean and the table also gives the standard deviation of the PDMS.
The scenes and stage 1 are shared with ``examples/grpo_navsim.py`` (same ``--out``), and made if absent.

    python examples/ablate_rewards.py --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
from pathlib import Path

import torch

# the main job's helpers: `python examples/ablate_rewards.py` puts examples/ first on sys.path
from grpo_navsim import build_parser, grpo_config, prepare_scenes, prepare_stage1

from explorevla_rl import defaults
from explorevla_rl.eval.evaluate import evaluate
from explorevla_rl.eval.tables import COLUMNS, markdown_table, to_json
from explorevla_rl.rewards import PDMReward, RewardModule
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.training.builders import load_policy_model, resolve_device
from explorevla_rl.training.grpo import train_grpo

#: Table 5 rows: name -> GRPOConfig changes (None: the stage-1 policy itself)
TABLE5 = {"stage 1": None, "control: no reward (anchors only)": {"reward": "pdms"},
          "PDMS reward": {"reward": "pdms"}, "bonus only": {"reward": "bonus"},
          "PDMS + gated bonus": {"reward": "safety_gated"}}
#: the row that ``--gain-row`` adds to Table 5: the gated reward with the entropy-gain bonus
GAIN_ROW = "PDMS + gated entropy-gain bonus"
#: the row trained with every reward 0 (the PDMS is still scored and logged, with weight 0)
CONTROL = "control: no reward (anchors only)"
#: Table 6 rows: the safety threshold delta of the gated reward
DELTAS = (0.0, 0.3, 0.6, 0.9)


def _mean_rows(results: list[dict], version: str) -> dict:
    """Per-column means over seeds, plus the PDMS standard deviation."""
    names = [name for _, name, _ in COLUMNS[version]]
    row = {n: statistics.fmean(r[n] for r in results) if all(r[n] is not None for r in results) else None
           for n in names}
    score = names[-1]
    row[f"{score}_std"] = statistics.stdev(r[score] for r in results) if len(results) > 1 else 0.0
    row["num_seeds"] = len(results)
    return row


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """This script's flags, then the main job's (sizes, steps, --out, ...), which it shares."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "),
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                parents=[build_parser(add_help=False)])
    p.add_argument("--seeds", type=int, nargs="+", default=[0],
                   help="GRPO seeds of every row; cells are means over them, with the PDMS std")
    p.add_argument("--skip-delta-sweep", action="store_true", help="only Table 5 (no Table 6 delta sweep)")
    p.add_argument("--gain-row", action="store_true",
                   help=f"add the Table 5 row {GAIN_ROW!r} (bonus_signal='entropy_gain')")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    scenes_dir = prepare_scenes(args)
    stage1_dir = prepare_stage1(args, scenes_dir, device)
    test_scenes = SceneDataset(scenes_dir, split="test")
    version = "v1"

    runs: dict[str, dict | None] = dict(TABLE5)
    if args.gain_row:
        runs[GAIN_ROW] = {"reward": "safety_gated", "bonus_signal": "entropy_gain"}
    table5_rows = list(runs)  # before the delta sweep joins
    sweep = [] if args.skip_delta_sweep else [f"delta = {delta}" for delta in DELTAS]
    for name, delta in zip(sweep, DELTAS):
        if delta != defaults.SAFETY_DELTA:  # the default delta is Table 5's last row: not run twice
            runs[name] = {"reward": "safety_gated", "safety_delta": delta}
    results: dict[str, list[dict]] = {name: [] for name in runs}
    for name, changes in runs.items():
        for seed in args.seeds:
            if changes is None:
                checkpoint = stage1_dir
            else:
                tag = re.sub(r"[^a-z0-9.]+", "_", name.lower().replace("+", "plus")).strip("_")  # folder
                out_dir = args.out / "ablate" / f"{tag}_seed{seed}"
                print(f"== {name}, seed {seed} -> {out_dir}")
                config = grpo_config(args, scenes_dir, stage1_dir, out_dir, device=device, seed=seed,
                                     eval_every=0, **changes)
                reward = None
                if name == CONTROL:
                    reward = RewardModule([PDMReward(config.pdm_version)], weights=[0.0])
                checkpoint = Path(train_grpo(config, reward=reward)["checkpoint"])
            model = load_policy_model(checkpoint, device=device)
            results[name].append(evaluate(model, test_scenes, version=version))
    for name, delta in zip(sweep, DELTAS):
        if delta == defaults.SAFETY_DELTA:
            results[name] = results["PDMS + gated bonus"]
    rows = {name: _mean_rows(r, version) for name, r in results.items()}
    table5 = markdown_table({n: rows[n] for n in table5_rows}, version=version)
    std = ", ".join(f"{n}: {rows[n]['pdms_std'] * 100:.1f}" for n in rows)
    print("\nTable 5 (rewards), test split, mean over seeds", args.seeds)
    print(table5)
    text = f"Table 5 (rewards), seeds {args.seeds}\n\n{table5}\n"
    if not args.skip_delta_sweep:
        table6 = markdown_table({n: rows[n] for n in sweep}, version=version)
        print("\nTable 6 (safety threshold delta of the gated reward)")
        print(table6)
        text += f"\nTable 6 (delta), seeds {args.seeds}\n\n{table6}\n"
    print(f"\nPDMS std over seeds (x100): {std}")
    text += f"\nPDMS std over seeds (x100): {std}\n"
    (args.out / "ablation.md").write_text(text)
    (args.out / "ablation.json").write_text(to_json({"seeds": args.seeds, "rows": rows, "runs": results,
                                                     "command": " ".join(["python", *sys.argv])}))
    print(f"wrote {args.out / 'ablation.md'} and {args.out / 'ablation.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

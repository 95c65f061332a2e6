"""The paper's Table 4 on the synthetic world: does learning to generate the future help planning?

Stage 1 is trained with and without its generation objectives (the masked-token losses of the future
RGB and depth frames) and the planning PDMS of its mean trajectory is measured on the test split, over
several seeds. Rows: planning only (no pre-training, SFT on the trajectory loss alone, the same number of
SFT steps), + future RGB, + future depth, + both (the main job's stage 1). Everything else is the main
job's stage 1 (``examples/grpo_navsim.py``: same ``--out`` scenes, model size, steps); the main job's own
checkpoint is reused for its seed's "both" row when it is there.

    python examples/ablate_generation.py --seeds 0 1 2
    python examples/ablate_generation.py --seeds 0 1 2 --rows none both     # two rows only
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

# the main job's helpers: `python examples/ablate_generation.py` puts examples/ first on sys.path
from grpo_navsim import build_parser, prepare_scenes, stage1_config

from explorevla_rl.eval.evaluate import evaluate
from explorevla_rl.eval.tables import COLUMNS, markdown_table, to_json
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.training.builders import resolve_device
from explorevla_rl.training.stage1 import train_stage1
from explorevla_rl.world_model.checkpoint import load_checkpoint, read_extra

#: Table 4 rows: key -> (label, Stage1Config changes)
TABLE4 = {
    "none": ("planning only", dict(rgb_loss_weight=0.0, depth_loss_weight=0.0, pretrain_steps=0)),
    "rgb": ("+ future RGB", dict(depth_loss_weight=0.0)),
    "depth": ("+ future depth", dict(rgb_loss_weight=0.0)),
    "both": ("+ future RGB and depth", {}),
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """This script's flags, then the main job's (sizes, steps, --out, ...), which it shares."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "),
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                                parents=[build_parser(add_help=False)])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2],
                   help="stage-1 seeds of every row; cells are means over them, with the PDMS std")
    p.add_argument("--rows", nargs="+", choices=sorted(TABLE4), default=list(TABLE4),
                   help="which rows to train: none (planning only), rgb, depth, both")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    own = args
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    scenes_dir = prepare_scenes(args)
    test_scenes = SceneDataset(scenes_dir, split="test")
    version = "v1"
    runs: dict[str, list[dict]] = {key: [] for key in own.rows}
    seconds: dict[str, list[float]] = {key: [] for key in own.rows}
    for key in own.rows:
        label, changes = TABLE4[key]
        for seed in own.seeds:
            main_job = args.out / "stage1"
            if key == "both" and seed == args.seed and (main_job / "config.json").is_file() \
                    and read_extra(main_job).get("complete", False):
                out_dir = main_job
            else:
                out_dir = args.out / "ablate_generation" / f"{key}_seed{seed}"
                print(f"== {label}, seed {seed} -> {out_dir}")
                t = time.perf_counter()
                train_stage1(stage1_config(args, scenes_dir, out_dir, device=device, seed=seed, **changes))
                seconds[key].append(time.perf_counter() - t)
            model, _ = load_checkpoint(out_dir, device=device)
            result = evaluate(model, test_scenes, version=version)
            result["seed"], result["checkpoint"] = seed, str(out_dir)
            runs[key].append(result)
            print(f"   {label}, seed {seed}: PDMS {result['pdms'] * 100:.1f}")
    rows, lines = {}, []
    for key, results in runs.items():
        label, pdms = TABLE4[key][0], [r["pdms"] for r in results]
        rows[label] = {name: statistics.fmean(r[name] for r in results) for _, name, _ in COLUMNS[version]}
        rows[label]["pdms_std"] = statistics.stdev(pdms) if len(pdms) > 1 else 0.0
        seeds = ", ".join(f"seed {r['seed']} {r['pdms'] * 100:.1f}" for r in results)
        lines.append(f"- {label}: {seeds} (mean {statistics.fmean(pdms) * 100:.1f} "
                     f"+- {rows[label]['pdms_std'] * 100:.1f})")
    table = markdown_table(rows, version=version)
    per_seed = "\n".join(lines)
    text = (f"Table 4 (stage 1 with and without the generation objectives), test split "
            f"({len(test_scenes)} scenes), mean over seeds {own.seeds}\n\n{table}\n\n"
            f"PDMS per seed:\n{per_seed}\n")
    print("\n" + text)
    (args.out / "ablate_generation.md").write_text(text)
    (args.out / "ablate_generation.json").write_text(to_json({
        "seeds": own.seeds, "rows": rows, "runs": runs, "train_seconds": seconds,
        "command": " ".join(["python", *sys.argv])}))
    print(f"wrote {args.out / 'ablate_generation.md'} and {args.out / 'ablate_generation.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``explorevla-rl eval``: the paper's tables for a checkpoint on a scene split.

``--checkpoint`` is a GRPO checkpoint file (``OUT_DIR/checkpoints/last.pt``) or a stage-1 checkpoint
directory. ``--metric pdms`` (default) prints the NAVSIM PDMS / EPDMS table; ``--metric nuscenes`` the
open-loop L2 and collision rate at 1, 2, 3 s under the ST-P3 and UniAD protocols (the paper's Table 8)
on a converted nuScenes split (``explorevla-rl convert nuscenes``, then ``--split val``). Prints the
markdown table and writes ``metrics.json`` and ``table.md`` under ``--out``.

Example:
    >>> import argparse
    >>> from explorevla_rl.eval.commands import register
    >>> parser = argparse.ArgumentParser(); register(parser.add_subparsers())
    >>> args = parser.parse_args(["eval", "--scenes", "data", "--checkpoint", "ck", "--best-of-n", "6"])
    >>> args.split, args.version, args.best_of_n, args.metric
    ('test', 'v1', 6, 'pdms')
    >>> parser.parse_args(["eval", "--scenes", "d", "--checkpoint", "ck", "--metric", "nuscenes"]).metric
    'nuscenes'
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from explorevla_rl import defaults

METRICS = ("pdms", "nuscenes")


def _run_name(checkpoint: str | Path) -> str:
    checkpoint = Path(checkpoint)
    return checkpoint.name if checkpoint.is_dir() else checkpoint.parent.parent.name  # the run's directory


def _write(out: str | None, payload: dict, table: str) -> None:
    from explorevla_rl.eval.tables import to_json

    if out is None:
        return
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").write_text(to_json(payload))
    (out_dir / "table.md").write_text(table + "\n")
    print(f"\nwrote {out_dir / 'metrics.json'} and {out_dir / 'table.md'}")


def _run(args: argparse.Namespace) -> int:
    if args.metric == "nuscenes":
        return _run_nuscenes(args)
    from explorevla_rl.eval.evaluate import evaluate
    from explorevla_rl.eval.tables import markdown_table
    from explorevla_rl.training.builders import load_policy_model

    model = load_policy_model(args.checkpoint, device=args.device)
    result = evaluate(model, args.scenes, split=args.split, version=args.version, best_of_n=args.best_of_n,
                      batch_size=args.batch_size, max_scenes=args.max_scenes, seed=args.seed)
    name = _run_name(args.checkpoint)
    rows = {name: result}
    if args.best_of_n is not None:
        rows[f"{name} (best of {args.best_of_n})†"] = result[f"best_of_{args.best_of_n}"]
    table = markdown_table(rows, version=args.version)
    print(f"{args.split} split, {result['num_scenes']} scenes, NAVSIM {args.version}\n")
    print(table)
    if args.best_of_n is not None:
        table += "\n\n" + best_of_n_note(args.best_of_n, seed=args.seed)
        print("\n" + best_of_n_note(args.best_of_n, seed=args.seed))
    _write(args.out, {"checkpoint": str(args.checkpoint), "split": args.split, "seed": args.seed, **result},
           table)
    return 0


def best_of_n_note(n: int, *, seed: int) -> str:
    """The footnote of a table's † rows.

    Example:
        >>> best_of_n_note(6, seed=0)[:61]
        '† best of 6: for each scene the policy samples 6 trajectories'
    """
    return (f"† best of {n}: for each scene the policy samples {n} trajectories (seed {seed}) and the PDM "
            "scorer keeps the highest-scoring one; an oracle upper bound that needs the scorer at test time, "
            "not a score of the policy's own plan (the row above it)")


def _run_nuscenes(args: argparse.Namespace) -> int:
    from explorevla_rl.eval.nuscenes_metrics import REAR_AXLE_EGO_CENTER_OFFSET_M, evaluate_planning, table8
    from explorevla_rl.training.builders import load_policy_model

    if args.best_of_n is not None:
        print("error: --best-of-n picks samples by PDM score; it does not apply to --metric nuscenes",
              file=sys.stderr)
        return 2
    offset_m = args.ego_center_offset_m
    if offset_m is None:
        offset_m = REAR_AXLE_EGO_CENTER_OFFSET_M
    model = load_policy_model(args.checkpoint, device=args.device)
    try:
        result = evaluate_planning(model, args.scenes, split=args.split, batch_size=args.batch_size,
                                   max_scenes=args.max_scenes, ego_center_offset_m=offset_m)
    except ValueError as err:
        print(f"error: {err} (a converted nuScenes dataset has the splits train and val: pass --split val)",
              file=sys.stderr)
        return 1
    _, table = table8({_run_name(args.checkpoint): result})
    print(f"{args.split} split, {result['num_scenes']} scenes, nuScenes open-loop planning "
          f"(L2 in m, collision in %)\n")
    print(table)
    payload = {"checkpoint": str(args.checkpoint), "split": args.split, "metric": "nuscenes",
               "ego_center_offset_m": offset_m, **result}
    _write(args.out, payload, table)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``eval`` command."""
    parser = subparsers.add_parser("eval", description=__doc__.splitlines()[0],
                                   help="PDMS / EPDMS or nuScenes L2 / collision tables of a checkpoint")
    parser.add_argument("--scenes", required=True, help="scene dataset directory")
    parser.add_argument("--checkpoint", required=True,
                        help="GRPO checkpoint file (checkpoints/last.pt) or stage-1 checkpoint directory")
    parser.add_argument("--metric", choices=METRICS, default="pdms",
                        help="pdms: NAVSIM PDM score table; nuscenes: L2 and collision rate at 1/2/3 s, "
                        "ST-P3 and UniAD protocols (Table 8) (default %(default)s)")
    parser.add_argument("--split", default="test",
                        help="which split of the dataset (default %(default)s; converted nuScenes data: val)")
    parser.add_argument("--version", choices=("v1", "v2"), default="v1",
                        help="v1: PDMS (NC, DAC, TTC, Comf., EP); v2: EPDMS (--metric pdms; default "
                        "%(default)s)")
    parser.add_argument("--best-of-n", type=int, nargs="?", const=defaults.BEST_OF_N, default=None,
                        metavar="N",
                        help=f"also report the best of N samples per scene, chosen by the scorer (the † row: "
                             f"an oracle upper bound); N {defaults.BEST_OF_N} when given without a value "
                             "(--metric pdms)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the --best-of-n samples: equal seeds give equal tables (default "
                        "%(default)s)")
    parser.add_argument("--ego-center-offset-m", type=float, default=None, metavar="M",
                        help="--metric nuscenes: ego box centre ahead of each rear-axle waypoint (default: "
                        "where ST-P3 / UniAD put it, eval.nuscenes_metrics.REAR_AXLE_EGO_CENTER_OFFSET_M)")
    parser.add_argument("--out", default=None, metavar="DIR", help="write metrics.json and table.md here")
    parser.add_argument("--batch-size", type=int, default=16,
                        help="scenes planned and scored per forward pass (default %(default)s)")
    parser.add_argument("--max-scenes", type=int, default=None, metavar="N",
                        help="evaluate only the first N scenes of the split (default: all)")
    parser.add_argument("--device", default="auto",
                        help="auto (cuda when available), cpu, cuda, cuda:1, ... (default %(default)s)")
    parser.set_defaults(func=_run)

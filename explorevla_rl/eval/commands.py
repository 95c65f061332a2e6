"""``explorevla-rl eval``: the paper's tables for a checkpoint on a scene split.

``--checkpoint`` is a GRPO checkpoint file (``OUT_DIR/checkpoints/last.pt``) or a stage-1 checkpoint
directory. Prints the markdown table and writes ``metrics.json`` and ``table.md`` under ``--out``.

Example:
    >>> import argparse
    >>> from explorevla_rl.eval.commands import register
    >>> parser = argparse.ArgumentParser(); register(parser.add_subparsers())
    >>> args = parser.parse_args(["eval", "--scenes", "data", "--checkpoint", "ck", "--best-of-n", "6"])
    >>> args.split, args.version, args.best_of_n
    ('test', 'v1', 6)
"""

from __future__ import annotations

import argparse
from pathlib import Path

from explorevla_rl import defaults


def _run(args: argparse.Namespace) -> int:
    from explorevla_rl.eval.evaluate import evaluate
    from explorevla_rl.eval.tables import markdown_table, to_json
    from explorevla_rl.training.builders import load_policy_model

    model = load_policy_model(args.checkpoint, device=args.device)
    result = evaluate(model, args.scenes, split=args.split, version=args.version, best_of_n=args.best_of_n,
                      batch_size=args.batch_size, max_scenes=args.max_scenes)
    checkpoint = Path(args.checkpoint)
    name = checkpoint.name if checkpoint.is_dir() else checkpoint.parent.parent.name  # the run's directory
    rows = {name: result}
    if args.best_of_n is not None:
        rows[f"{name} (best of {args.best_of_n})†"] = result[f"best_of_{args.best_of_n}"]
    table = markdown_table(rows, version=args.version)
    print(f"{args.split} split, {result['num_scenes']} scenes, NAVSIM {args.version}\n")
    print(table)
    if args.out is not None:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(to_json({"checkpoint": str(args.checkpoint), "split": args.split,
                                                   **result}))
        (out / "table.md").write_text(table + "\n")
        print(f"\nwrote {out / 'metrics.json'} and {out / 'table.md'}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``eval`` command."""
    parser = subparsers.add_parser("eval", help="PDMS / EPDMS tables of a checkpoint on a scene split",
                                   description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", required=True, help="scene dataset directory")
    parser.add_argument("--checkpoint", required=True,
                        help="GRPO checkpoint file (checkpoints/last.pt) or stage-1 checkpoint directory")
    parser.add_argument("--split", default="test")
    parser.add_argument("--version", choices=("v1", "v2"), default="v1",
                        help="v1: PDMS (NC, DAC, TTC, Comf., EP); v2: EPDMS")
    parser.add_argument("--best-of-n", type=int, nargs="?", const=defaults.BEST_OF_N, default=None,
                        help=f"also report the best of N samples chosen by the scorer (default N "
                             f"{defaults.BEST_OF_N} when given without a value)")
    parser.add_argument("--out", default=None, help="write metrics.json and table.md here")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--max-scenes", type=int, default=None)
    parser.add_argument("--device", default="auto")
    parser.set_defaults(func=_run)

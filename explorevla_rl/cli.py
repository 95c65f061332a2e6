"""``explorevla-rl <command>``: a thin dispatcher; each subpackage registers its own commands.

Every ``<subpackage>/commands.py`` listed in `_COMMAND_MODULES` defines ``register(subparsers)``, which adds
its subcommands, each with ``set_defaults(func=...)`` taking the parsed ``argparse.Namespace`` and returning
an exit code.

Example:
    >>> from explorevla_rl.cli import build_parser
    >>> build_parser().prog
    'explorevla-rl'
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

_COMMAND_MODULES = (
    "explorevla_rl.scenes.commands",
    "explorevla_rl.scoring.commands",
    "explorevla_rl.world_model.commands",
    "explorevla_rl.training.commands",
    "explorevla_rl.eval.commands",
    "explorevla_rl.eval.closed_loop_cli",
    "explorevla_rl.convert.commands",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="explorevla-rl",
        description="RL post-training of driving policies on logged scenes: scene logs, NAVSIM PDM "
        "scoring, the world model and its exploration bonus, GRPO, evaluation, converters for real logs.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name != name:  # a real import error inside the module: surface it
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

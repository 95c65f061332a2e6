"""``explorevla-rl <command>``: a thin dispatcher; each subpackage registers its own commands.

Every ``<subpackage>/commands.py`` listed in `_COMMAND_MODULES` defines ``register(subparsers)``, which adds
its subcommands, each with ``set_defaults(func=...)`` taking the parsed ``argparse.Namespace`` and returning
an exit code. Building the parser imports no heavy module (torch, tensordict, matplotlib): each command
imports what it needs when it runs, so that ``--help`` answers at once.

A command that fails on bad input (a ``ValueError``, a missing file, an unknown name, a package that is
not installed) prints ``error: <message>`` and exits 2, as argparse does for a bad flag; ``--debug`` (before
or after the command) shows the traceback instead.

Example:
    >>> from explorevla_rl.cli import build_parser, main
    >>> args = build_parser().parse_args(["score-cases", "cases.jsonl.gz", "--debug"])
    >>> args.command, args.file, args.debug
    ('score-cases', 'cases.jsonl.gz', True)
    >>> main(["grpo", "--group-size", "1"])  # prints "error: group_size=1: ..." to stderr
    2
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
#: what a command may raise on bad input: printed as one ``error:`` line (the traceback with ``--debug``)
USER_ERRORS = (ValueError, OSError, LookupError, ImportError)
#: exit status of a command refused for bad input (argparse's for a bad flag)
USAGE_ERROR = 2
_DEBUG_HELP = "show the full traceback when the command fails"


def _add_debug_flag(parser: argparse.ArgumentParser) -> None:
    """``--debug`` on ``parser`` and on every (nested) subcommand, so that it may follow the command."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                if "--debug" not in sub._option_string_actions:
                    sub.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                                     help=_DEBUG_HELP)
                _add_debug_flag(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="explorevla-rl",
        description="RL post-training of driving policies on logged scenes: scene logs, NAVSIM PDM "
        "scoring, the world model and its exploration bonus, GRPO, evaluation, converters for real logs.",
    )
    parser.add_argument("--debug", action="store_true", help=_DEBUG_HELP)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    _add_debug_flag(parser)
    return parser


def error_message(err: BaseException) -> str:
    """One line naming what went wrong (a ``KeyError``'s message without the quotes ``str`` adds)."""
    if isinstance(err, KeyError) and len(err.args) == 1 and isinstance(err.args[0], str):
        return err.args[0]
    return str(err) or type(err).__name__


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return USAGE_ERROR
    if args.debug:
        return int(args.func(args) or 0)
    try:
        return int(args.func(args) or 0)
    except USER_ERRORS as err:
        print(f"error: {error_message(err)}\n(run with --debug for the traceback)", file=sys.stderr)
        return USAGE_ERROR


if __name__ == "__main__":
    sys.exit(main())

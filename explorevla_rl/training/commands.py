"""``explorevla-rl grpo``: stage-2 GRPO training from the command line.

Every `GRPOConfig` field is a flag (``--group-size 8``, ``--lora-target-modules q_proj v_proj``,
``--no-train-head``); ``--preset`` picks the starting values (``paper`` or ``small_cpu``) and flags given
on the command line override them. ``--resume`` continues from ``OUT_DIR/checkpoints/last.pt``.

Example:
    >>> import argparse
    >>> from explorevla_rl.training.commands import register, config_from_args
    >>> parser = argparse.ArgumentParser(); register(parser.add_subparsers())
    >>> args = parser.parse_args(["grpo", "--preset", "small_cpu", "--steps", "3", "--resume"])
    >>> config = config_from_args(args)
    >>> config.steps, config.resume, config.lora_rank
    (3, True, 8)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types
import typing
from typing import Any

from explorevla_rl.training.config import GRPOConfig, paper, small_cpu
from explorevla_rl.validation import finite_float

PRESETS = {"paper": paper, "small_cpu": small_cpu}
_SKIP = ("extra",)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _base_type(annotation: Any) -> tuple[Any, bool]:
    """(the non-None type, whether None is allowed) of a field annotation."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return args[0], True
    return annotation, False


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Add one flag per `GRPOConfig` field; unset flags stay ``None`` so that presets fill them."""
    hints = typing.get_type_hints(GRPOConfig)
    group = parser.add_argument_group("GRPOConfig fields (defaults: the chosen --preset)")
    for field in dataclasses.fields(GRPOConfig):
        if field.name in _SKIP:
            continue
        kind, _ = _base_type(hints[field.name])
        helptext = f"default {field.default!r}" if field.default is not dataclasses.MISSING else None
        if kind is bool:
            group.add_argument(_flag(field.name), action=argparse.BooleanOptionalAction, default=None,
                               help=helptext)
        elif typing.get_origin(kind) is tuple:
            group.add_argument(_flag(field.name), nargs="+", default=None, metavar="NAME", help=helptext)
        else:  # float flags refuse nan and inf as argparse refuses other bad values
            group.add_argument(_flag(field.name), type=finite_float if kind is float else kind, default=None,
                               help=helptext)


def config_from_args(args: argparse.Namespace) -> GRPOConfig:
    """The preset's config with every flag given on the command line applied (validated)."""
    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(GRPOConfig)
                 if f.name not in _SKIP and getattr(args, f.name, None) is not None}
    if overrides.get("lora_target_modules") is not None:
        overrides["lora_target_modules"] = tuple(overrides["lora_target_modules"])
    return PRESETS[args.preset](**overrides)


def _run(args: argparse.Namespace) -> int:
    from explorevla_rl.training.grpo import train_grpo

    config = config_from_args(args)
    summary = train_grpo(config)
    print(json.dumps({k: v for k, v in summary.items() if k != "history"}, indent=2, default=str))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``grpo`` command."""
    parser = subparsers.add_parser("grpo", help="stage-2 GRPO post-training with the safety-gated reward",
                                   description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="paper",
                        help="starting values of every field (flags override them)")
    add_config_arguments(parser)
    parser.set_defaults(func=_run)

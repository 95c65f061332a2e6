"""``explorevla-rl grpo``: stage-2 GRPO training from the command line.

Every `GRPOConfig` field is a flag (``--group-size 8``, ``--lora-target-modules q_proj v_proj``,
``--no-train-head``); ``--preset`` picks the starting values (``paper`` or ``small_cpu``) and flags given
on the command line override them. ``--resume`` continues from ``OUT_DIR/checkpoints/last.pt``.
``--reward NAME`` takes a recipe, any installed reward term (plug-ins too) or an import path, and
``--reward-term NAME[:WEIGHT]`` (repeatable) adds weighted terms.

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
import inspect
import json
import re
import types
import typing
from typing import Any

from explorevla_rl.training import config as config_module
from explorevla_rl.training.config import GRPOConfig, paper, small_cpu
from explorevla_rl.validation import finite_float, json_object

PRESETS = {"paper": paper, "small_cpu": small_cpu}
_SKIP = ("extra",)
#: fields whose value is one of a fixed set (the flag lists them and refuses anything else)
CHOICES = {"pdm_version": config_module.PDM_VERSIONS, "kl_estimator": config_module.KL_ESTIMATORS,
           "advantage_scale": config_module.ADVANTAGE_SCALES, "logger": config_module.LOGGERS,
           "collector_backend": config_module.COLLECTOR_BACKENDS, "noise": config_module.NOISE_MODELS,
           "policy": config_module.POLICIES, "lr_schedule": config_module.LR_SCHEDULES,
           "bonus_signal": config_module.BONUS_SIGNALS}
_FIELD = re.compile(r"^\s+(\w+):[^=]+=.*?(?:#:\s*(.*))?$")
_COMMENT = re.compile(r"^\s+#:\s?(.*)$")


def field_comments(cls: type) -> dict[str, str]:
    """Each dataclass field's ``#:`` comment (on its line, or the ``#:`` lines just above it), by name.

    Example:
        >>> field_comments(GRPOConfig)["group_size"]
        'G trajectories per scene'
    """
    out: dict[str, str] = {}
    above: list[str] = []
    for line in inspect.getsource(cls).splitlines():
        comment = _COMMENT.match(line)
        if comment:
            above.append(comment.group(1).strip())
            continue
        field = _FIELD.match(line)
        if field and not line.lstrip().startswith(("def ", "@", "#")):
            text = field.group(2) or " ".join(above)
            if text:
                out.setdefault(field.group(1), text.strip())
        above = []
    return out


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _base_type(annotation: Any) -> tuple[Any, bool]:
    """(the non-None type, whether None is allowed) of a field annotation."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return args[0], True
    return annotation, False


def _preset_defaults(name: str) -> str:
    """``"default 3e-06 (paper), 1e-05 (small_cpu)"``, or one value when the presets agree."""
    values = {preset: getattr(make(), name) for preset, make in PRESETS.items()}
    if len(set(map(repr, values.values()))) == 1:
        return f"default {next(iter(values.values()))!r}"
    return "default " + ", ".join(f"{value!r} ({preset})" for preset, value in values.items())


def _reward_help() -> str:
    """What ``--reward`` accepts, with every name installed here (plug-ins included)."""
    from explorevla_rl.rewards.plugins import available_reward_terms

    terms = ", ".join(sorted(available_reward_terms()))
    return (f"the reward: a recipe ({', '.join(config_module.REWARDS)}: PDMS + gated bonus, PDMS alone, "
            f"the bonus alone), a reward-term name ({terms}; plug-ins are entry points of group "
            "'explorevla_rl.rewards') or an import path pkg.module:Name")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Add one flag per `GRPOConfig` field; unset flags stay ``None`` so that presets fill them.

    Each flag's help is the field's ``#:`` comment in `explorevla_rl.training.config` and the presets'
    defaults; fields with a fixed set of values (`CHOICES`) list it.
    """
    hints = typing.get_type_hints(GRPOConfig)
    comments = field_comments(GRPOConfig)
    group = parser.add_argument_group("GRPOConfig fields (defaults: the chosen --preset)")
    for field in dataclasses.fields(GRPOConfig):
        if field.name in _SKIP:
            continue
        kind, _ = _base_type(hints[field.name])
        helptext = f"{comments.get(field.name, field.name)} ({_preset_defaults(field.name)})"
        if field.name == "reward":
            group.add_argument(_flag(field.name), default=None, metavar="NAME",
                               help=f"{_reward_help()} ({_preset_defaults(field.name)})")
        elif field.name == "reward_terms":
            group.add_argument("--reward-term", dest="reward_terms", action="append", default=None,
                               metavar="NAME[:WEIGHT]",
                               help="add a term to the reward with that weight (default 1); repeatable: "
                               "--reward-term pdm --reward-term lane_centering:0.1 is PDMS + 0.1 x lane "
                               "centering. Without --reward, the reward is these terms alone; NAME as for "
                               "--reward")
        elif kind is bool:
            group.add_argument(_flag(field.name), action=argparse.BooleanOptionalAction, default=None,
                               help=helptext)
        elif typing.get_origin(kind) is dict:  # e.g. --noise-settings '{"speed_std_mps": [0.5, 0.25]}'
            group.add_argument(_flag(field.name), type=json_object, default=None, metavar="JSON",
                               help=helptext)
        elif typing.get_origin(kind) is tuple:
            group.add_argument(_flag(field.name), nargs="+", default=None, metavar="NAME", help=helptext)
        elif field.name in CHOICES:
            group.add_argument(_flag(field.name), type=kind, default=None, choices=CHOICES[field.name],
                               help=helptext)
        else:  # float flags refuse nan and inf as argparse refuses other bad values
            group.add_argument(_flag(field.name), type=finite_float if kind is float else kind, default=None,
                               help=helptext)


def config_from_args(args: argparse.Namespace) -> GRPOConfig:
    """The preset's config with every flag given on the command line applied (validated)."""
    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(GRPOConfig)
                 if f.name not in _SKIP and getattr(args, f.name, None) is not None}
    for name in ("lora_target_modules", "reward_terms"):
        if overrides.get(name) is not None:
            overrides[name] = tuple(overrides[name])
    if overrides.get("reward_terms") and "reward" not in overrides:
        overrides["reward"] = None  # --reward-term alone: the reward is those terms, not the preset's recipe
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

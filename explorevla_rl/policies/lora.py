"""LoRA adapters through peft on a plain ``nn.Module`` (no ``PeftModel`` wrapper), and the reference policy.

`apply_lora` injects peft LoRA layers into the model **in place** (``peft.inject_adapter_in_model``), so
the object keeps its class and methods (``model.plan`` ...). Only the adapters train, plus, with
``train_head=True``, the trajectory head, which peft wraps as a ``modules_to_save`` copy: the original
head stays untouched. With the adapters disabled (`adapters_disabled`) the same object in memory is
therefore exactly the model it was before `apply_lora`: the GRPO reference policy and the stage-1 world
model, never a second copy of the backbone.

Example:
    >>> import torch
    >>> from torch import nn
    >>> from explorevla_rl.policies.lora import adapters_disabled, apply_lora, trainable_parameters
    >>> class Net(nn.Module):
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.blocks = nn.ModuleList([nn.ModuleDict({"q_proj": nn.Linear(4, 4)})])
    ...         self.trajectory_head = nn.Linear(4, 2)
    ...     def forward(self, x):
    ...         return self.trajectory_head(self.blocks[0]["q_proj"](x))
    >>> net = apply_lora(Net(), rank=2, alpha=4, target_modules=["q_proj"])
    >>> [n for n, _ in net.named_parameters() if _.requires_grad][:2]
    ['blocks.0.q_proj.lora_A.default.weight', 'blocks.0.q_proj.lora_B.default.weight']
    >>> with adapters_disabled(net):
    ...     y_ref = net(torch.ones(1, 4))
    >>> torch.equal(y_ref, net(torch.ones(1, 4)))  # B = 0 at initialisation: policy == reference
    True
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import torch
from peft import LoraConfig, inject_adapter_in_model
from peft.functional import get_peft_model_state_dict, set_peft_model_state_dict
from peft.tuners.tuners_utils import BaseTunerLayer
from peft.utils.other import AuxiliaryTrainingWrapper
from safetensors.torch import load_file, save_file
from torch import nn

from explorevla_rl import defaults

__all__ = [
    "ADAPTER_CONFIG_FILE",
    "ADAPTER_WEIGHTS_FILE",
    "HEAD_MODULE_NAMES",
    "adapters_disabled",
    "apply_lora",
    "has_adapters",
    "load_adapters",
    "merge_adapters",
    "save_adapters",
    "trainable_parameters",
]

ADAPTER_NAME = "default"
#: file names inside an adapter folder (the same as peft's ``save_pretrained``)
ADAPTER_WEIGHTS_FILE = "adapter_model.safetensors"
ADAPTER_CONFIG_FILE = "adapter_config.json"
#: attribute names recognised as the trajectory head when the model has no ``lora_head_modules()``
HEAD_MODULE_NAMES = ("trajectory_head", "traj_head", "plan_head")


def _tuner_layers(module: nn.Module) -> list[nn.Module]:
    """peft's LoRA layers and ``modules_to_save`` wrappers inside ``module``."""
    return [m for m in module.modules() if isinstance(m, (BaseTunerLayer, AuxiliaryTrainingWrapper))]


def has_adapters(module: nn.Module) -> bool:
    """True when ``module`` (a model, or an actor holding one) contains peft LoRA layers."""
    return any(isinstance(m, BaseTunerLayer) for m in module.modules())


def trainable_parameters(module: nn.Module) -> list[nn.Parameter]:
    """The parameters that require grad (what to hand to the optimizer after `apply_lora`)."""
    return [p for p in module.parameters() if p.requires_grad]


def _matches(name: str, pattern: str) -> bool:
    """peft's list matching: a module name equal to the pattern or ending with ``"." + pattern``."""
    return name == pattern or name.endswith("." + pattern)


def _linear_names(model: nn.Module) -> list[str]:
    return [n for n, m in model.named_modules() if isinstance(m, nn.Linear)]


def _block_linear_names(model: nn.Module) -> list[str]:
    """``nn.Linear`` modules that live inside an ``nn.ModuleList`` (the transformer blocks)."""
    list_prefixes = [n + "." for n, m in model.named_modules() if isinstance(m, nn.ModuleList) and n]
    return [n for n in _linear_names(model) if any(n.startswith(p) for p in list_prefixes)]


def _candidates(model: nn.Module, limit: int = 40) -> str:
    names = _linear_names(model)
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names) - limit} more)" if len(names) > limit else "")


def _resolve_targets(model: nn.Module, target_modules: Sequence[str] | str | None,
                     head_modules: Sequence[str]) -> list[str] | str:
    if target_modules is None:
        if callable(getattr(model, "lora_target_modules", None)):
            target_modules = list(model.lora_target_modules())
        else:
            target_modules = [n for n in _block_linear_names(model)
                              if not any(_matches(n, h) or n.startswith(h + ".") for h in head_modules)]
            if not target_modules:
                raise ValueError(f"{type(model).__name__} has no lora_target_modules() and no nn.Linear "
                                 f"inside an nn.ModuleList (transformer blocks); pass target_modules=[...]. "
                                 f"Linear modules: {_candidates(model)}")
    names = [n for n, _ in model.named_modules()]
    if isinstance(target_modules, str):
        if not any(re.fullmatch(target_modules, n) for n in names):
            raise ValueError(f"LoRA target regex {target_modules!r} matches no module of "
                             f"{type(model).__name__}; "
                             f"candidate Linear modules: {_candidates(model)}")
        return target_modules
    target_modules = list(target_modules)
    if not target_modules:
        raise ValueError("target_modules is empty: give at least one module name or suffix, e.g. ['q_proj']")
    for pattern in target_modules:
        if not any(_matches(n, pattern) for n in names):
            raise ValueError(f"LoRA target {pattern!r} matches no module of {type(model).__name__} "
                             f"(patterns match a module name or its dotted suffix); candidate Linear "
                             f"modules: {_candidates(model)}")
    return target_modules


def _resolve_head(model: nn.Module, head_modules: Sequence[str] | None, train_head: bool) -> list[str]:
    if not train_head:
        return []
    if head_modules is None:
        if callable(getattr(model, "lora_head_modules", None)):
            head_modules = list(model.lora_head_modules())
        else:
            head_modules = [n for n in HEAD_MODULE_NAMES if isinstance(getattr(model, n, None), nn.Module)]
        if not head_modules:
            children = ", ".join(n for n, _ in model.named_children())
            raise ValueError(f"train_head=True but {type(model).__name__} has no lora_head_modules() and no "
                             f"attribute named one of {HEAD_MODULE_NAMES}; pass head_modules=[...] or "
                             f"train_head=False. "
                             f"Child modules: {children}")
    names = [n for n, _ in model.named_modules()]
    for head in head_modules:
        if head not in names:
            raise ValueError(f"head module {head!r} is not a module of {type(model).__name__}; "
                             f"child modules: {', '.join(n for n, _ in model.named_children())}")
    return list(head_modules)


def apply_lora(model: nn.Module, *, rank: int = defaults.LORA_RANK, alpha: float = defaults.LORA_ALPHA,
               dropout: float = defaults.LORA_DROPOUT, target_modules: Sequence[str] | str | None = None,
               train_head: bool = True, head_modules: Sequence[str] | None = None) -> nn.Module:
    """Inject peft LoRA adapters into ``model`` in place and freeze everything else; returns ``model``.

    Args:
        rank, alpha, dropout: ``LoraConfig(r=, lora_alpha=, lora_dropout=)``. Keep ``dropout=0`` (the
            default) so that the first GRPO importance ratio is exactly 1.
        target_modules: module names or dotted suffixes (``["q_proj", "v_proj"]``), or one regex string
            matched against full module names. Default: ``model.lora_target_modules()`` when the model has
            it, else every ``nn.Linear`` inside an ``nn.ModuleList`` (the transformer blocks). A pattern
            that matches no module raises a ``ValueError`` listing the candidate names.
        train_head: also train the trajectory head, as a peft ``modules_to_save`` copy (the original head
            is kept, so disabled adapters give back the original model exactly).
        head_modules: names of the head modules; default ``model.lora_head_modules()`` when the model has
            it, else the attributes named in `HEAD_MODULE_NAMES`.

    Only LoRA weights (and the head copy) require grad afterwards; LoRA ``B`` starts at zero so the
    adapted model equals the base model until the first update.
    """
    if has_adapters(model):
        raise ValueError(f"{type(model).__name__} already has LoRA adapters; use load_adapters to replace "
                         f"their weights or merge_adapters before adding new ones")
    if rank < 1:
        raise ValueError(f"rank must be >= 1, got {rank}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    heads = _resolve_head(model, head_modules, train_head)
    targets = _resolve_targets(model, target_modules, heads)
    config = LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=dropout, target_modules=targets,
                        modules_to_save=heads or None, bias="none", task_type=None)
    inject_adapter_in_model(config, model, adapter_name=ADAPTER_NAME)
    return model


def _require_adapters(module: nn.Module) -> list[nn.Module]:
    layers = _tuner_layers(module)
    if not layers:
        raise ValueError(f"{type(module).__name__} has no LoRA adapters: call "
                         f"explorevla_rl.policies.apply_lora(model) first")
    return layers


@contextmanager
def adapters_disabled(module: nn.Module) -> Iterator[nn.Module]:
    """Run ``module`` (a model or an actor holding it) with every LoRA adapter and head copy switched off.

    Inside the block the forward is the original model's (the GRPO reference policy). On exit every
    layer is restored to its previous state, and so is each parameter's ``requires_grad`` (peft toggles
    it when switching adapters). Nesting is allowed.
    """
    layers = _require_adapters(module)
    requires_grad = [(p, p.requires_grad) for p in module.parameters()]
    was_disabled = [layer.disable_adapters for layer in layers]
    for layer in layers:
        layer.enable_adapters(False)
    try:
        yield module
    finally:
        for layer, disabled in zip(layers, was_disabled):
            layer.enable_adapters(not disabled)
        for p, flag in requires_grad:
            p.requires_grad_(flag)


def save_adapters(model: nn.Module, path: str | os.PathLike) -> Path:
    """Write the adapter (and head copy) weights and their ``LoraConfig`` to the folder ``path``.

    Files: ``adapter_model.safetensors`` and ``adapter_config.json`` (peft's names), each written to a
    temporary file then renamed. The base model is not saved. Returns the folder.
    """
    _require_adapters(model)
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    state = get_peft_model_state_dict(model, adapter_name=ADAPTER_NAME)
    state = {k: v.detach().contiguous() for k, v in state.items()}
    config = model.peft_config[ADAPTER_NAME].to_dict()
    config = {k: (sorted(v) if isinstance(v, set) else v) for k, v in config.items()}
    weights_tmp = folder / (ADAPTER_WEIGHTS_FILE + ".tmp")
    config_tmp = folder / (ADAPTER_CONFIG_FILE + ".tmp")
    save_file(state, str(weights_tmp))
    config_tmp.write_text(json.dumps(config, indent=2, default=str))
    os.replace(weights_tmp, folder / ADAPTER_WEIGHTS_FILE)
    os.replace(config_tmp, folder / ADAPTER_CONFIG_FILE)
    return folder


def load_adapters(model: nn.Module, path: str | os.PathLike) -> nn.Module:
    """Load adapters saved by `save_adapters` into ``model`` (in place); returns ``model``.

    A model without adapters first gets them from the saved ``LoraConfig`` (the same targets, rank and
    head), so ``load_adapters(fresh_base_model, folder)`` rebuilds the trained policy. Missing or
    unexpected adapter weights raise a ``ValueError`` naming them.
    """
    folder = Path(path)
    weights_file, config_file = folder / ADAPTER_WEIGHTS_FILE, folder / ADAPTER_CONFIG_FILE
    for f in (weights_file, config_file):
        if not f.is_file():
            raise FileNotFoundError(f"{f} not found: expected a folder written by save_adapters "
                                    f"({ADAPTER_WEIGHTS_FILE} and {ADAPTER_CONFIG_FILE})")
    if not has_adapters(model):
        try:
            config = LoraConfig.from_pretrained(str(folder))
        except (TypeError, ValueError, json.JSONDecodeError) as err:
            raise ValueError(f"{config_file} is not a valid LoraConfig: {err}") from err
        inject_adapter_in_model(config, model, adapter_name=ADAPTER_NAME)
    state = load_file(str(weights_file), device=str(next(model.parameters()).device))
    expected = set(get_peft_model_state_dict(model, adapter_name=ADAPTER_NAME))
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise ValueError(f"{weights_file} does not fit {type(model).__name__}'s adapters: missing "
                         f"{missing[:10]}, unexpected {unexpected[:10]} (saved with another target list or "
                         f"model?)")
    set_peft_model_state_dict(model, state, adapter_name=ADAPTER_NAME)
    return model


def _get_parent(model: nn.Module, name: str) -> tuple[nn.Module, str]:
    parent_name, _, child = name.rpartition(".")
    return (model.get_submodule(parent_name) if parent_name else model), child


@torch.no_grad()
def merge_adapters(model: nn.Module) -> nn.Module:
    """Fold the LoRA weights into the base ``nn.Linear`` layers and remove peft's layers, in place.

    Trained head copies (``modules_to_save``) replace the original heads. Afterwards the model has its
    original module types, no adapters (so no reference policy either) and the same outputs as the
    adapted model up to float rounding. Returns ``model``.
    """
    _require_adapters(model)
    tuner_names = [n for n, m in model.named_modules() if isinstance(m, BaseTunerLayer)]
    # outermost wrappers only (LoRA layers never nest; wrappers are not inside LoRA layers)
    targets = [(n, m) for n, m in model.named_modules()
               if isinstance(m, (BaseTunerLayer, AuxiliaryTrainingWrapper))
               and not any(n.startswith(t + ".") for t in tuner_names)]
    for name, module in targets:
        parent, child = _get_parent(model, name)
        if hasattr(module, "unload_and_optionally_merge_module"):
            replacement = module.unload_and_optionally_merge_module(merge=True, safe_merge=False,
                                                                     adapter_names=None)
        else:
            module.merge(safe_merge=False)
            replacement = module.get_base_layer()
        setattr(parent, child, replacement)
    if hasattr(model, "peft_config"):
        del model.peft_config
    return model

"""Loading and saving the Hugging Face backbone (`HFUnifiedModel`) from and to local folders only.

* `load_causal_lm`: a ``save_pretrained`` folder of a ``*ForCausalLM`` (Phi);
* `load_image_tokenizer`: a `save_tokenizer` folder, checked against the expected scale;
* `load_showo_checkpoint` / `backbone_from_showo`: a Show-o checkpoint (``showo.*`` Phi weights) and its
  vocabulary layout, wrapped as an `HFUnifiedModel`;
* `save_backbone` / `load_backbone`: a trained backbone (LM, image tokenizer, added heads, config).

Every ``from_pretrained`` passes ``local_files_only=True``; a hub id is refused with a
``FileNotFoundError``. Set ``HF_HUB_OFFLINE=1`` before importing transformers as well. See
``docs/real_backbone.md`` for the folder layouts.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from explorevla_rl import defaults
from explorevla_rl.world_model.checkpoint import atomic_write_bytes, load_tokenizer, save_tokenizer
from explorevla_rl.world_model.hf_backbone import BackboneConfig, HFUnifiedModel, tokenize_commands
from explorevla_rl.world_model.tokenizer import ImageTokenizer

__all__ = [
    "SHOWO_NUM_NEW_SPECIAL_TOKENS",
    "ShowoCheckpoint",
    "backbone_from_showo",
    "load_backbone",
    "load_causal_lm",
    "load_image_tokenizer",
    "load_showo_checkpoint",
    "save_backbone",
]

#: Show-o's new tokens between the text vocabulary and the image codes ([PAD] + 9 task/image specials)
SHOWO_NUM_NEW_SPECIAL_TOKENS = 10
BACKBONE_CONFIG, HEADS_WEIGHTS, LM_DIR, TOKENIZER_DIR = (
    "backbone.json",
    "heads.safetensors",
    "lm",
    "tokenizer",
)
FORMAT_VERSION = 1


def _local_dir(path: str | os.PathLike, what: str, needs: Sequence[str] = ("config.json",)) -> Path:
    folder = Path(path)
    if not folder.is_dir():
        raise FileNotFoundError(
            f"{what}: {str(path)!r} is not a local folder (models are loaded from local "
            f"files only, never from the hub; download it first and pass its folder)"
        )
    for name in needs:
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{what}: {folder} has no {name}")
    return folder


def load_causal_lm(
    path: str | os.PathLike,
    *,
    dtype: torch.dtype = torch.float32,
    attn_implementation: str = "sdpa",
    device: torch.device | str = "cpu",
) -> nn.Module:
    """``AutoModelForCausalLM.from_pretrained(path, local_files_only=True)`` on a folder written by
    ``save_pretrained`` (``config.json`` + ``model.safetensors``)."""
    from transformers import AutoModelForCausalLM

    folder = _local_dir(path, "causal LM")
    lm = AutoModelForCausalLM.from_pretrained(
        str(folder), local_files_only=True, dtype=dtype, attn_implementation=attn_implementation
    )
    return lm.to(device)


def load_image_tokenizer(
    path: str | os.PathLike,
    *,
    codebook_size: int | None = None,
    image_hw: tuple[int, int] | None = None,
    device: torch.device | str = "cpu",
) -> ImageTokenizer:
    """The frozen MAGVIT-v2-style LFQ tokenizer from a `save_tokenizer` folder, checked against the
    expected scale (real scale: ``codebook_size=defaults.CODEBOOK_SIZE_REAL``,
    ``image_hw=defaults.IMAGE_HW_REAL``)."""
    tok = load_tokenizer(_local_dir(path, "image tokenizer"), device=device)
    if codebook_size is not None and tok.config.codebook_size != codebook_size:
        raise ValueError(
            f"{path}: tokenizer codebook_size is {tok.config.codebook_size}, expected {codebook_size}"
        )
    if image_hw is not None and tuple(tok.config.image_hw) != tuple(image_hw):
        raise ValueError(f"{path}: tokenizer image_hw is {tok.config.image_hw}, expected {tuple(image_hw)}")
    return tok


@dataclass
class ShowoCheckpoint:
    """A Show-o checkpoint's LM and its vocabulary layout (`load_showo_checkpoint`).

    Example:
        >>> ckpt = ShowoCheckpoint(lm=nn.Identity(), llm_vocab_size=16, codebook_size=8,
        ...                        code_offset=16 + SHOWO_NUM_NEW_SPECIAL_TOKENS, mask_token_id=34,
        ...                        num_vq_tokens=4)
        >>> ckpt.code_offset, ckpt.code_offset + ckpt.codebook_size == ckpt.mask_token_id
        (26, True)
    """

    lm: nn.Module
    llm_vocab_size: int
    codebook_size: int
    code_offset: int
    mask_token_id: int
    num_vq_tokens: int


def load_showo_checkpoint(
    path: str | os.PathLike,
    *,
    llm_config: str | os.PathLike | Any | None = None,
    dtype: torch.dtype = torch.float32,
    attn_implementation: str = "sdpa",
    device: torch.device | str = "cpu",
) -> ShowoCheckpoint:
    """Load a Show-o checkpoint folder (``config.json`` + ``model.safetensors`` or ``pytorch_model.bin``).

    Show-o's weights are a ``PhiForCausalLM`` stored under the prefix ``showo.`` (``showo.model.*``,
    ``showo.lm_head.*``) with the embeddings resized to ``vocab_size``. The Phi config comes from
    ``llm_config`` (a local folder with Phi's ``config.json``, or a ``PretrainedConfig``), else from the
    checkpoint's ``llm_model_path`` when that is a local folder. Image code c is token
    ``llm_vocab_size + 10 + c``; the mask token is ``vocab_size - 1``. Other top-level weights (the
    optional CLIP projector ``mm_projector.*``) are not part of the LM and are ignored; missing LM
    weights raise a ``ValueError`` naming them.
    """
    from transformers import AutoConfig, AutoModelForCausalLM, PretrainedConfig

    folder = _local_dir(path, "Show-o checkpoint")
    try:
        meta = json.loads((folder / "config.json").read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{folder / 'config.json'}: invalid JSON at line {err.lineno}: {err.msg}") from err
    for key in ("vocab_size", "llm_vocab_size"):
        if key not in meta:
            raise ValueError(f"{folder / 'config.json'} has no {key!r}: not a Show-o config")
    if llm_config is None:
        llm_config = meta.get("llm_model_path", "")
    if not isinstance(llm_config, PretrainedConfig):
        llm_config = AutoConfig.from_pretrained(
            str(_local_dir(llm_config, "Show-o llm_model_path")), local_files_only=True
        )
    llm_config._attn_implementation = attn_implementation
    lm = AutoModelForCausalLM.from_config(llm_config, attn_implementation=attn_implementation)
    lm.resize_token_embeddings(int(meta["vocab_size"]))
    if (folder / "model.safetensors").is_file():
        state = load_file(str(folder / "model.safetensors"))
    elif (folder / "pytorch_model.bin").is_file():
        state = torch.load(folder / "pytorch_model.bin", map_location="cpu", weights_only=True)
    else:
        raise FileNotFoundError(f"{folder} has neither model.safetensors nor pytorch_model.bin")
    lm_state = {k[len("showo.") :]: v for k, v in state.items() if k.startswith("showo.")}
    missing, unexpected = lm.load_state_dict(lm_state, strict=False)
    tied = {"lm_head.weight"} if getattr(llm_config, "tie_word_embeddings", False) else set()
    missing = [k for k in missing if k not in tied]
    if missing or unexpected:
        raise ValueError(
            f"{folder}: the showo.* weights do not fit {type(lm).__name__} (vocab_size "
            f"{meta['vocab_size']}): missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
    codebook_size = int(meta.get("codebook_size", defaults.CODEBOOK_SIZE_REAL))
    return ShowoCheckpoint(
        lm=lm.to(device=device, dtype=dtype),
        llm_vocab_size=int(meta["llm_vocab_size"]),
        codebook_size=codebook_size,
        code_offset=int(meta["llm_vocab_size"]) + SHOWO_NUM_NEW_SPECIAL_TOKENS,
        mask_token_id=int(meta["vocab_size"]) - 1,
        num_vq_tokens=int(meta.get("num_vq_tokens", 256)),
    )


def backbone_from_showo(
    path: str | os.PathLike,
    *,
    tokenizer: nn.Module,
    text_tokenizer: Any = None,
    command_token_ids: Sequence[Sequence[int]] | None = None,
    llm_config: str | os.PathLike | Any | None = None,
    dtype: torch.dtype = torch.float32,
    attn_implementation: str = "sdpa",
    device: torch.device | str = "cpu",
    **config: Any,
) -> HFUnifiedModel:
    """An `HFUnifiedModel` on a Show-o checkpoint (`load_showo_checkpoint`) and an image tokenizer.

    The command texts come from ``text_tokenizer`` (Phi's tokenizer, loaded locally with
    ``AutoTokenizer.from_pretrained(dir, local_files_only=True)``; led by its BOS id) or from explicit
    ``command_token_ids``. Padding uses Show-o's ``[PAD]`` (the first new token, ``llm_vocab_size``).
    ``config`` overrides other `BackboneConfig` fields. The added ego, trajectory and head modules are
    freshly initialised: train them in stage 1 before GRPO.
    """
    ckpt = load_showo_checkpoint(
        path, llm_config=llm_config, dtype=dtype, attn_implementation=attn_implementation, device=device
    )
    if tokenizer.config.codebook_size != ckpt.codebook_size:
        raise ValueError(
            f"{path}: Show-o has {ckpt.codebook_size} image codes, the tokenizer "
            f"{tokenizer.config.codebook_size} (TokenizerConfig.codebook_size)"
        )
    if command_token_ids is None:
        if text_tokenizer is None:
            raise ValueError("backbone_from_showo needs text_tokenizer= (Phi's, local) or command_token_ids=")
        command_token_ids = tokenize_commands(text_tokenizer, bos_token_id=text_tokenizer.bos_token_id)
    cfg = BackboneConfig(
        rgb_code_offset=ckpt.code_offset,
        mask_token_id=ckpt.mask_token_id,
        command_token_ids=tuple(tuple(ids) for ids in command_token_ids),
        **{"pad_token_id": ckpt.llm_vocab_size, **config},
    )
    return HFUnifiedModel(ckpt.lm, config=cfg, tokenizer=tokenizer).to(device)


def save_backbone(path: str | os.PathLike, model: HFUnifiedModel) -> Path:
    """Write ``lm/`` (``save_pretrained``), ``tokenizer/``, ``heads.safetensors`` and ``backbone.json``
    (last, so a folder with it is complete). A model with LoRA adapters is refused: save the base before
    `apply_lora` and the adapters with `save_adapters`, or `merge_adapters` first."""
    from explorevla_rl.policies.lora import has_adapters

    if has_adapters(model):
        raise ValueError(
            "save_backbone got a model with LoRA adapters: save them with policies.save_adapters "
            "(and the base model before apply_lora), or fold them in with policies.merge_adapters first"
        )
    if not isinstance(model.tokenizer, ImageTokenizer):
        raise TypeError(
            f"save_backbone saves ImageTokenizer tokenizers only, got {type(model.tokenizer).__name__}"
        )
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    model.lm.save_pretrained(str(out / LM_DIR))
    save_tokenizer(out / TOKENIZER_DIR, model.tokenizer)
    tmp = out / (HEADS_WEIGHTS + ".tmp")
    save_file({k: v.detach().cpu().contiguous() for k, v in model.heads_state_dict().items()}, str(tmp))
    os.replace(tmp, out / HEADS_WEIGHTS)
    meta = {"kind": "hf_backbone", "format_version": FORMAT_VERSION, "backbone": model.config.to_dict()}
    atomic_write_bytes(out / BACKBONE_CONFIG, json.dumps(meta, indent=2).encode())
    return out


def load_backbone(
    path: str | os.PathLike,
    *,
    dtype: torch.dtype = torch.float32,
    attn_implementation: str = "sdpa",
    device: torch.device | str = "cpu",
) -> HFUnifiedModel:
    """Rebuild an `HFUnifiedModel` (eval mode) from a `save_backbone` folder, local files only."""
    folder = _local_dir(path, "HF backbone", needs=(BACKBONE_CONFIG, HEADS_WEIGHTS))
    meta = json.loads((folder / BACKBONE_CONFIG).read_text())
    if meta.get("kind") != "hf_backbone" or meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{folder / BACKBONE_CONFIG}: kind {meta.get('kind')!r} version "
            f"{meta.get('format_version')}, expected 'hf_backbone' version {FORMAT_VERSION}"
        )
    lm = load_causal_lm(folder / LM_DIR, dtype=dtype, attn_implementation=attn_implementation)
    model = HFUnifiedModel(
        lm, config=BackboneConfig(**meta["backbone"]), tokenizer=load_tokenizer(folder / TOKENIZER_DIR)
    )
    heads = load_file(str(folder / HEADS_WEIGHTS))
    expected = set(model.heads_state_dict())
    if set(heads) != expected:
        raise ValueError(
            f"{folder / HEADS_WEIGHTS}: missing {sorted(expected - set(heads))}, unexpected "
            f"{sorted(set(heads) - expected)}"
        )
    model.load_state_dict(heads, strict=False)
    return model.to(device).eval()

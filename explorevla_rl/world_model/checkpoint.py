"""Checkpoints: a directory with ``model.safetensors`` (weights) and ``config.json`` (config, normalizer).

Each file is written atomically (to ``name.tmp``, then ``os.replace``), ``config.json`` last, so a
directory with a ``config.json`` always holds a complete checkpoint. The tokenizer alone is saved the
same way (``kind: "tokenizer"``).

Example:
    >>> import tempfile, torch
    >>> from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    >>> from explorevla_rl.world_model.model import UnifiedModel
    >>> from explorevla_rl.world_model.checkpoint import load_checkpoint, save_checkpoint
    >>> tiny = TokenizerConfig(image_hw=(16, 16), downsample=8, codebook_size=16)
    >>> cfg = ModelConfig(tokenizer=tiny, dim=16,
    ...                   num_layers=1, num_heads=2)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     _ = save_checkpoint(d, UnifiedModel(cfg))
    ...     model, normalizer = load_checkpoint(d)
    >>> model.config.dim, normalizer is None
    (16, True)
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.model import UnifiedModel
from explorevla_rl.world_model.normalizer import EntropyNormalizer
from explorevla_rl.world_model.tokenizer import ImageTokenizer

__all__ = [
    "atomic_write_bytes",
    "load_checkpoint",
    "load_normalizers",
    "load_tokenizer",
    "read_extra",
    "save_checkpoint",
    "save_tokenizer",
]

FORMAT_VERSION = 1
WEIGHTS, CONFIG = "model.safetensors", "config.json"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through ``path.tmp`` and ``os.replace`` (never a half-written file)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _save(path: str | os.PathLike, module: torch.nn.Module, meta: dict[str, Any]) -> Path:
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    tmp = out / (WEIGHTS + ".tmp")
    save_file(tensors, str(tmp))
    os.replace(tmp, out / WEIGHTS)
    atomic_write_bytes(
        out / CONFIG, json.dumps({"format_version": FORMAT_VERSION, **meta}, indent=2).encode()
    )
    return out


def _read_config(path: Path, kind: str) -> dict[str, Any]:
    cfg_path, weights = path / CONFIG, path / WEIGHTS
    if not cfg_path.is_file() or not weights.is_file():
        raise FileNotFoundError(
            f"{path} is not a {kind} checkpoint: expected {CONFIG} and {WEIGHTS} in it "
            f"(make one with explorevla-rl train-stage1 / train-tokenizer)"
        )
    try:
        meta = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{cfg_path}: invalid JSON at line {err.lineno} column {err.colno}: {err.msg}"
        ) from err
    if meta.get("kind") != kind:
        raise ValueError(f"{path} holds a {meta.get('kind')!r} checkpoint, expected {kind!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{cfg_path}: format_version {meta.get('format_version')} is not supported "
            f"(this library reads {FORMAT_VERSION})"
        )
    return meta


def _load_weights(module: torch.nn.Module, path: Path, device: torch.device | str) -> None:
    state = load_file(str(path / WEIGHTS), device=str(device))
    expected = module.state_dict()
    reshaped = [f"{name} {tuple(value.shape)} vs {tuple(expected[name].shape)}"
                for name, value in state.items()
                if name in expected and tuple(value.shape) != tuple(expected[name].shape)]
    if reshaped:
        sizes = getattr(module, "config", None)
        built = (f" (config: dim {sizes.dim}, num_layers {sizes.num_layers}, num_heads {sizes.num_heads})"
                 if hasattr(sizes, "dim") else "")
        raise ValueError(
            f"{path / WEIGHTS} holds weights of another model size than {path / CONFIG} describes{built}: "
            f"{', '.join(reshaped[:4])}{' ...' if len(reshaped) > 4 else ''} (file vs config); save the "
            "checkpoint again with save_checkpoint, or restore the config.json written with these weights"
        )
    missing, unexpected = module.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(
            f"{path / WEIGHTS} does not match the config: missing {missing[:5]}, unexpected {unexpected[:5]}"
        )


def save_checkpoint(
    path: str | os.PathLike,
    model: UnifiedModel,
    normalizer: EntropyNormalizer | None = None,
    *,
    extra: dict[str, Any] | None = None,
    extra_normalizers: dict[str, EntropyNormalizer] | None = None,
) -> Path:
    """Save the unified model (with its tokenizer) and the bonus normalizer. Returns the directory.

    ``extra_normalizers`` (name -> normalizer, e.g. ``{"entropy_gain": ...}``) are stored beside the main
    one; `load_normalizers` returns them all.
    """
    meta = {
        "kind": "unified_model",
        "model": model.config.to_dict(),
        "normalizer": None if normalizer is None else normalizer.state_dict(),
        "normalizers": {k: v.state_dict() for k, v in (extra_normalizers or {}).items()},
        "extra": extra or {},
    }
    return _save(path, model, meta)


def load_checkpoint(
    path: str | os.PathLike, *, device: torch.device | str = "cpu"
) -> tuple[UnifiedModel, EntropyNormalizer | None]:
    """Load ``(model in eval mode, normalizer or None)`` from a `save_checkpoint` directory."""
    path = Path(path)
    meta = _read_config(path, "unified_model")
    model = UnifiedModel(ModelConfig(**meta["model"]))
    _load_weights(model, path, device)
    model.to(device).eval()
    norm = None if meta.get("normalizer") is None else EntropyNormalizer.from_state_dict(meta["normalizer"])
    return model, norm


def load_normalizers(path: str | os.PathLike) -> dict[str, EntropyNormalizer]:
    """Every normalizer of a checkpoint, by signal name (the main one under its ``signal``)."""
    meta = _read_config(Path(path), "unified_model")
    out = {k: EntropyNormalizer.from_state_dict(v) for k, v in meta.get("normalizers", {}).items()}
    if meta.get("normalizer") is not None:
        main = EntropyNormalizer.from_state_dict(meta["normalizer"])
        out[main.signal] = main
    return out


def save_tokenizer(
    path: str | os.PathLike, tokenizer: ImageTokenizer, *, extra: dict[str, Any] | None = None
) -> Path:
    meta = {"kind": "tokenizer", "tokenizer": dataclasses.asdict(tokenizer.config), "extra": extra or {}}
    return _save(path, tokenizer, meta)


def load_tokenizer(path: str | os.PathLike, *, device: torch.device | str = "cpu") -> ImageTokenizer:
    path = Path(path)
    meta = _read_config(path, "tokenizer")
    tok = ImageTokenizer(TokenizerConfig.from_dict(meta["tokenizer"]))
    _load_weights(tok, path, device)
    return tok.to(device).eval()


def read_extra(path: str | os.PathLike) -> dict[str, Any]:
    """The ``extra`` metadata of a checkpoint (e.g. training step, reconstruction metrics)."""
    meta = json.loads((Path(path) / CONFIG).read_text())
    return meta.get("extra", {})

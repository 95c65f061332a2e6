"""Checkpoints: a directory with ``model.safetensors`` (weights) and ``config.json`` (config, normalizer).

Each file is written atomically (to ``name.tmp``, then ``os.replace``), ``config.json`` last, so a
directory with a ``config.json`` always holds a complete checkpoint. The tokenizer alone is saved the
same way (``kind: "tokenizer"``). Loading reads the weights file's header first and builds the model
described by ``config.json`` on the meta device: a config that does not match the weights (another
size, a crafted ``dim``) is refused before a model of its size is allocated, and a cut or damaged
weights file is refused by name; ``config.json`` records the SHA-256 of the weights, so a changed byte
of a tensor is refused too.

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
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from explorevla_rl.world_model.agent_perception import AgentPerception, AgentPerceptionConfig
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.model import UnifiedModel
from explorevla_rl.world_model.normalizer import EntropyNormalizer
from explorevla_rl.world_model.tokenizer import ImageTokenizer

__all__ = [
    "atomic_write_bytes",
    "load_agent_perception",
    "load_checkpoint",
    "load_normalizers",
    "load_tokenizer",
    "read_extra",
    "save_agent_perception",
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
    meta = {"format_version": FORMAT_VERSION, **meta, "weights_sha256": _sha256(out / WEIGHTS)}
    atomic_write_bytes(out / CONFIG, json.dumps(meta, indent=2).encode())
    return out


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _check_weights_hash(path: Path, meta: dict[str, Any]) -> None:
    """The weights file is the one ``config.json`` was written with (checkpoints older than the hash have
    none and are not checked)."""
    want = meta.get("weights_sha256")
    if want is not None and want != _sha256(path / WEIGHTS):
        raise ValueError(
            f"{path / WEIGHTS} is not the file {path / CONFIG} was written with (its SHA-256 differs): it "
            "was damaged or replaced; restore it from a copy of the checkpoint, or train again"
        )


def _config(cls, meta: dict[str, Any], key: str, path: Path, older: dict[str, Any] | None = None):
    """``cls(**meta[key])``, or a ValueError naming the config file (an unknown field, a bad value).
    ``older``: the values of fields that checkpoints written before those fields existed lack."""
    values = meta.get(key)
    if not isinstance(values, dict):
        raise ValueError(f"{path / CONFIG}: '{key}' must be an object of {cls.__name__} fields")
    try:
        return cls(**{**(older or {}), **values})
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path / CONFIG}: not a valid {cls.__name__} ({err})") from err


def _normalizer(state: Any, path: Path, key: str) -> EntropyNormalizer:
    """The normalizer stored under ``key`` of ``config.json``, or a ValueError naming the file and key."""
    if not isinstance(state, dict):
        raise ValueError(
            f"{path / CONFIG}: '{key}' must be a normalizer state object, got {type(state).__name__}"
        )
    try:
        return EntropyNormalizer.from_state_dict(state)
    except (KeyError, ValueError, TypeError) as err:
        raise ValueError(f"{path / CONFIG}: '{key}' is not a normalizer state ({err})") from err


def _read_config(path: Path, kind: str) -> dict[str, Any]:
    cfg_path, weights = path / CONFIG, path / WEIGHTS
    if not cfg_path.is_file() or not weights.is_file():
        raise FileNotFoundError(
            f"{path} is not a {kind} checkpoint: expected {CONFIG} and {WEIGHTS} in it "
            f"(make one with explorevla-rl train-stage1 / train-tokenizer / train-perception)"
        )
    try:
        meta = json.loads(cfg_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{cfg_path}: invalid JSON at line {err.lineno} column {err.colno}: {err.msg}"
        ) from err
    except (UnicodeDecodeError, RecursionError) as err:
        raise ValueError(f"{cfg_path}: not a checkpoint config ({type(err).__name__}: {err})") from err
    if not isinstance(meta, dict):
        raise ValueError(f"{cfg_path}: expected a JSON object, got {type(meta).__name__}")
    if meta.get("kind") != kind:
        raise ValueError(f"{path} holds a {meta.get('kind')!r} checkpoint, expected {kind!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{cfg_path}: format_version {meta.get('format_version')} is not supported "
            f"(this library reads {FORMAT_VERSION})"
        )
    return meta


def _weight_shapes(path: Path) -> dict[str, tuple[int, ...]]:
    """The tensor shapes stored in ``path/model.safetensors``, read from its header (no tensor is loaded)."""
    weights = path / WEIGHTS
    try:
        with safe_open(str(weights), framework="pt") as fh:
            return {name: tuple(fh.get_slice(name).get_shape()) for name in fh.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError) as err:
        raise ValueError(
            f"{weights}: not a readable safetensors file ({err}): it was cut short or damaged; restore it "
            "from a copy of the checkpoint, or train again"
        ) from err


def _build_checked(build, path: Path, shapes: dict[str, tuple[int, ...]], what: str) -> torch.nn.Module:
    """``build()`` once on the meta device (no memory) to compare its tensor names and shapes with the
    weights file's, then for real: a config that does not describe the weights is refused before a
    model of its size is allocated."""
    try:
        with torch.device("meta"):
            skeleton = build()
    except (TypeError, ValueError, RuntimeError, OverflowError) as err:  # sizes that overflow torch's
        first = (str(err).strip().splitlines() or [""])[0][:300]  # (its C++ frames left out)
        raise ValueError(
            f"{path / CONFIG}: not a valid {what} config ({type(err).__name__}: {first})"
        ) from err
    _check_shapes(skeleton, path, shapes)
    return build()


def _check_shapes(module: torch.nn.Module, path: Path, shapes: dict[str, tuple[int, ...]]) -> None:
    expected = {name: tuple(t.shape) for name, t in module.state_dict().items()}
    reshaped = [f"{name} {shape} vs {expected[name]}" for name, shape in shapes.items()
                if name in expected and shape != expected[name]]
    if reshaped:
        sizes = getattr(module, "config", None)
        built = (f" (config: dim {sizes.dim}, num_layers {sizes.num_layers}, num_heads {sizes.num_heads})"
                 if hasattr(sizes, "dim") else "")
        raise ValueError(
            f"{path / WEIGHTS} holds weights of another model size than {path / CONFIG} describes{built}: "
            f"{', '.join(reshaped[:4])}{' ...' if len(reshaped) > 4 else ''} (file vs config); save the "
            "checkpoint again with save_checkpoint, or restore the config.json written with these weights"
        )
    missing = sorted(set(expected) - set(shapes))
    unexpected = sorted(set(shapes) - set(expected))
    if missing or unexpected:
        raise ValueError(
            f"{path / WEIGHTS} does not match the config: missing {missing[:5]}, unexpected {unexpected[:5]}"
        )


def _plausible_layers(config: ModelConfig, path: Path, shapes: dict[str, tuple[int, ...]]) -> None:
    """A config cannot have more layers than the weights file has tensors (building them would take as
    long as the number asks, even on the meta device)."""
    if config.num_layers > len(shapes):
        raise ValueError(
            f"{path / CONFIG} asks for {config.num_layers} transformer layers, but {path / WEIGHTS} holds "
            f"only {len(shapes)} tensors: the config does not belong to these weights"
        )


def _load_weights(module: torch.nn.Module, path: Path, device: torch.device | str) -> None:
    try:
        state = load_file(str(path / WEIGHTS), device=str(device))
    except (SafetensorError, OSError, ValueError) as err:
        raise ValueError(
            f"{path / WEIGHTS}: not a readable safetensors file ({err}): it was cut short or damaged; "
            "restore it from a copy of the checkpoint, or train again"
        ) from err
    _check_shapes(module, path, {name: tuple(value.shape) for name, value in state.items()})
    module.load_state_dict(state)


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
    shapes = _weight_shapes(path)
    _check_weights_hash(path, meta)
    config = _config(ModelConfig, meta, "model", path)
    _plausible_layers(config, path, shapes)
    model = _build_checked(lambda: UnifiedModel(config), path, shapes, "model")
    _load_weights(model, path, device)
    model.to(device).eval()
    norm = None if meta.get("normalizer") is None else _normalizer(meta["normalizer"], path, "normalizer")
    return model, norm


def load_normalizers(path: str | os.PathLike) -> dict[str, EntropyNormalizer]:
    """Every normalizer of a checkpoint, by signal name (the main one under its ``signal``)."""
    meta = _read_config(Path(path), "unified_model")
    listed = meta.get("normalizers", {})
    if not isinstance(listed, dict):
        raise ValueError(f"{Path(path) / CONFIG}: 'normalizers' must be an object of normalizer states")
    out = {k: _normalizer(v, Path(path), f"normalizers.{k}") for k, v in listed.items()}
    if meta.get("normalizer") is not None:
        main = _normalizer(meta["normalizer"], Path(path), "normalizer")
        out[main.signal] = main
    return out


def save_tokenizer(
    path: str | os.PathLike, tokenizer: ImageTokenizer, *, extra: dict[str, Any] | None = None
) -> Path:
    meta = {"kind": "tokenizer", "tokenizer": dataclasses.asdict(tokenizer.config), "extra": extra or {}}
    return _save(path, tokenizer, meta)


def _load_one_module(path: str | os.PathLike, kind: str, config_cls: type, key: str,
                     build: Any, device: torch.device | str,
                     older: dict[str, Any] | None = None) -> torch.nn.Module:
    """A checkpoint of one config (``config.json[key]``) and one module, checked as `load_checkpoint`
    checks: the kind, the weights' hash, and the config against the weights' shapes before building
    (``older``: as in `_config`)."""
    path = Path(path)
    meta = _read_config(path, kind)
    shapes = _weight_shapes(path)
    _check_weights_hash(path, meta)
    config = _config(config_cls, meta, key, path, older)
    module = _build_checked(lambda: build(config), path, shapes, kind.replace("_", " "))
    _load_weights(module, path, device)
    return module.to(device).eval()


def load_tokenizer(path: str | os.PathLike, *, device: torch.device | str = "cpu") -> ImageTokenizer:
    return _load_one_module(path, "tokenizer", TokenizerConfig, "tokenizer", ImageTokenizer, device)


def save_agent_perception(
    path: str | os.PathLike, net: AgentPerception, *, extra: dict[str, Any] | None = None
) -> Path:
    """Save an `AgentPerception` (its weights and target standardization, ``kind: "agent_perception"``)."""
    meta = {"kind": "agent_perception", "perception": net.config.to_dict(), "extra": extra or {}}
    return _save(path, net, meta)


def load_agent_perception(path: str | os.PathLike, *, device: torch.device | str = "cpu") -> AgentPerception:
    """Load a `save_agent_perception` directory: the network frozen, in eval mode. A checkpoint from before
    `AgentPerceptionConfig.inputs` existed read stacked frames."""
    net = _load_one_module(path, "agent_perception", AgentPerceptionConfig, "perception", AgentPerception,
                           device, older={"inputs": "frames"})
    return net.requires_grad_(False)


def read_extra(path: str | os.PathLike) -> dict[str, Any]:
    """The ``extra`` metadata of a checkpoint (e.g. training step, reconstruction metrics)."""
    meta = json.loads((Path(path) / CONFIG).read_text())
    return meta.get("extra", {})

"""Atomic training checkpoints: trainable parameters, optimizer, RNG states, normalizer and run position.

A checkpoint is one ``torch.save`` file written to ``<path>.tmp``, flushed and fsync-ed, then moved over
``path`` with `os.replace` (atomic on POSIX), and the directory entry is fsync-ed: a run killed at any
instant leaves either the previous checkpoint or the new one, never a torn file. Files load with
``torch.load(weights_only=True)``: the RNG states are stored as tensors and plain Python values; a file
holding other objects is refused, never unpickled. The payload records the SHA-256 of its own content
(`content_hash`), so a changed byte of a stored tensor is refused instead of loaded.

Only parameters that train (``requires_grad``; the LoRA adapters and optionally the head) are stored; the
frozen base comes from the stage-1 checkpoint the run started from.

Example:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> from explorevla_rl.training.checkpoint import save_training_state, load_training_state
    >>> model = torch.nn.Linear(2, 2)
    >>> opt = torch.optim.AdamW(model.parameters(), lr=0.1)
    >>> path = Path(tempfile.mkdtemp()) / "last.pt"
    >>> save_training_state(path, model=model, optimizer=opt, position={"step": 3})
    PosixPath('...last.pt')
    >>> with torch.no_grad():
    ...     _ = model.weight.zero_()
    >>> load_training_state(path, model=model, optimizer=opt)["position"]
    {'step': 3}
    >>> bool(model.weight.abs().sum() > 0)
    True
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import io
import os
import pickle
import random
import re
import shutil
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT = "explorevla-rl/grpo-checkpoint"
#: 2: a residual policy's head outputs its coefficients in units of the noise model's stds (1: raw units)
FORMAT_VERSION = 2
#: the first version whose residual heads speak in exploration stds (`ResidualPlanner`)
RESIDUAL_STD_UNITS_SINCE = 2


# --------------------------------------------------------------------------------------------------
# RNG states
def rng_state() -> dict[str, Any]:
    """The torch (CPU and every CUDA device), numpy and Python RNG states, as checkpoint-safe values."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": py_version, "state": list(py_state), "gauss_next": py_gauss},
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore what `rng_state` returned."""
    torch.set_rng_state(state["torch"])
    np_state = state["numpy"]
    np.random.set_state((np_state["kind"], np_state["keys"].numpy().astype(np.uint32), np_state["pos"],
                         np_state["has_gauss"], np_state["cached_gaussian"]))
    py = state["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available():
        cuda_states = state["cuda"]
        if len(cuda_states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda_states)


# --------------------------------------------------------------------------------------------------
# Parameters
def trainable_state_dict(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Detached CPU copies of the parameters that train (``requires_grad``), by name."""
    return {name: p.detach().to("cpu", copy=True) for name, p in model.named_parameters() if p.requires_grad}


def load_trainable_state_dict(model: torch.nn.Module, state: Mapping[str, torch.Tensor], *,
                              source: str = "checkpoint") -> None:
    """Copy ``state`` into the model's parameters of the same names; every trainable one must be there."""
    params = dict(model.named_parameters())
    missing = sorted(n for n, p in params.items() if p.requires_grad and n not in state)
    unknown = sorted(n for n in state if n not in params)
    if missing or unknown:
        raise ValueError(f"{source}: parameters do not match the model (missing {missing[:5]}"
                         f"{'...' if len(missing) > 5 else ''}, unknown {unknown[:5]}"
                         f"{'...' if len(unknown) > 5 else ''}); was the checkpoint written with the same "
                         "stage-1 model and LoRA settings (lora_rank, lora_alpha, lora_target_modules, "
                         "train_head)?")
    with torch.no_grad():
        for name, value in state.items():
            target = params[name]
            if target.shape != value.shape:
                raise ValueError(f"{source}: parameter {name!r} has shape {tuple(value.shape)}, the "
                                 f"model's has {tuple(target.shape)}; the LoRA settings differ from the "
                                 "checkpoint's")
            target.copy_(value.to(target.device, target.dtype))


# --------------------------------------------------------------------------------------------------
# The model a checkpoint belongs to
def model_config_of(model: torch.nn.Module) -> dict[str, Any] | None:
    """The model's architecture settings as plain values (``model.config.to_dict()``), or None without one.

    Example:
        >>> model_config_of(torch.nn.Linear(2, 2)) is None
        True
    """
    config = getattr(model, "config", None)
    to_dict = getattr(config, "to_dict", None)
    if not callable(to_dict):
        return None
    return _plain(to_dict())


def _config_defaults(model: torch.nn.Module) -> dict[str, Any]:
    """The default settings of ``model``'s config class, or ``{}`` when it has no argument-free default."""
    config_type = type(getattr(model, "config", None))
    if not dataclasses.is_dataclass(config_type):
        return {}
    required = [f.name for f in dataclasses.fields(config_type)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    return {} if required else _plain(config_type().to_dict())


def _plain(value: Any) -> Any:
    """Tuples as lists, recursively (what a stored config compares as)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


def _flat(values: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, Mapping):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


#: settings that change neither the parameters nor what they compute (a run may change them)
_FREE_MODEL_FIELDS = ("log_std_min", "log_std_max", "attn_implementation")


def check_model_config(payload: Mapping[str, Any], model: torch.nn.Module, *,
                       source: str = "checkpoint") -> None:
    """Refuse a checkpoint written for a model of another size or shape, naming each differing field.

    Compares the ``model_config`` stored by `save_training_state` with ``model``'s (checkpoints without one,
    or models without ``config.to_dict()``, are left to the parameter-shape check of
    `load_trainable_state_dict`). The sampling-std bounds and the attention kernel may differ.
    """
    saved, mine = payload.get("model_config"), model_config_of(model)
    if saved is None or mine is None:
        return
    # a field absent from an older checkpoint reads as its default, as loading a stage-1 config does
    saved_flat = {**_flat(_config_defaults(model)), **_flat(_plain(saved))}
    mine_flat = _flat(mine)
    names = sorted(set(saved_flat) | set(mine_flat))
    differing = [f"{name} {saved_flat.get(name)!r} vs {mine_flat.get(name)!r}" for name in names
                 if name.split(".")[-1] not in _FREE_MODEL_FIELDS
                 and saved_flat.get(name) != mine_flat.get(name)]
    if differing:
        raise ValueError(f"{source} was written for another model: {', '.join(differing)} (checkpoint vs "
                         "this model); set stage1_checkpoint to the stage-1 model the run was trained from, "
                         "or start a new out_dir")


# --------------------------------------------------------------------------------------------------
# Atomic file writes
def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save`` to ``path`` atomically (temporary file, fsync, `os.replace`, fsync of the directory).

    The object is serialized in memory first, so a full disk fails in a plain write: ``OSError`` (ENOSPC)
    naming the file and the bytes it needed. A failed write removes its temporary file; the previous
    checkpoint at ``path`` stays as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    data = buffer.getbuffer()
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            free = shutil.disk_usage(path.parent).free
            raise OSError(err.errno, f"no space left to write the checkpoint {path}: it needs {len(data):,} "
                          f"bytes, {free:,} are free; free some space or point out_dir at another disk "
                          f"(the previous checkpoint, if any, is intact)", str(path)) from err
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def save_training_state(path: str | os.PathLike, *, model: torch.nn.Module,
                        optimizer: torch.optim.Optimizer | None = None, normalizer: Any = None,
                        position: Mapping[str, Any] | None = None, config: Mapping[str, Any] | None = None,
                        include_rng: bool = True) -> Path:
    """Write a training checkpoint atomically and return its path.

    Args:
        model: its trainable parameters are stored.
        optimizer: its ``state_dict`` is stored.
        normalizer: anything with ``state_dict()`` (the entropy normalizer of the exploration bonus).
        position: where the run is (step, frames, sampler state...), plain values or tensors.
        config: the run configuration as a dict (stored for `explorevla-rl eval` and for checks on resume).

    The model's architecture (``model.config.to_dict()``, when it has one) is stored too, so that loading
    into a model of another size fails naming the differing fields (`check_model_config`).
    """
    payload: dict[str, Any] = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "trainable": trainable_state_dict(model),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "normalizer": normalizer.state_dict() if normalizer is not None else None,
        "position": dict(position or {}),
        "config": dict(config or {}),
        "model_config": model_config_of(model),
        "rng": rng_state() if include_rng else None,
    }
    payload["content_sha256"] = content_hash(payload)
    return atomic_torch_save(payload, path)


def content_hash(payload: Mapping[str, Any]) -> str:
    """SHA-256 of a checkpoint's content (every tensor's dtype, shape and bytes, every plain value), its
    ``content_sha256`` entry left out: a changed byte of a stored tensor no longer loads silently.

    Example:
        >>> a = {"w": torch.ones(2), "step": 3}
        >>> content_hash(a) == content_hash({"step": 3, "w": torch.ones(2)}), content_hash(a) == content_hash(
        ...     {"w": torch.tensor([1.0, 2.0]), "step": 3})
        (True, False)
    """
    digest = hashlib.sha256()

    def walk(value: Any) -> None:
        if isinstance(value, torch.Tensor):
            t = value.detach().to("cpu").contiguous()
            digest.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(value, Mapping):
            digest.update(b"{")
            for key in sorted(value, key=repr):
                if key != "content_sha256":
                    digest.update(repr(key).encode())
                    walk(value[key])
            digest.update(b"}")
        elif isinstance(value, list | tuple):
            digest.update(b"[" if isinstance(value, list) else b"(")
            for item in value:
                walk(item)
            digest.update(b"]")
        else:
            digest.update(f"{type(value).__name__}:{value!r};".encode())

    walk(payload)
    return digest.hexdigest()


def read_training_state(path: str | os.PathLike, *,
                        map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint file as a dict (no model needed), checking its format."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}; train with `explorevla-rl grpo --out-dir DIR` "
                                "first")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:  # objects other than tensors and plain values: never unpickled
        found = re.search(r"GLOBAL ([\w.]+)", str(err))
        what = f" ({found.group(1)})" if found else ""
        raise ValueError(f"{path}: not a GRPO checkpoint: it holds Python objects{what} other than tensors "
                         "and plain values, which are never unpickled (they could run code); delete it to "
                         "start afresh, or point out_dir elsewhere") from err
    except (RuntimeError, EOFError, ValueError, OSError, AttributeError, IndexError, KeyError, TypeError,
            UnicodeDecodeError, MemoryError, OverflowError, struct.error, AssertionError) as err:
        # AssertionError: torch's own checks of a damaged archive (``saved_id must be a tuple``)
        raise ValueError(f"{path}: not a readable training checkpoint ({type(err).__name__}: "
                         f"{str(err)[:300]}); delete it to start afresh") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"{path}: not an explorevla-rl GRPO checkpoint (format {found!r}, "
                         f"expected {FORMAT!r})")
    if payload.get("format_version", 0) > FORMAT_VERSION:
        raise ValueError(f"{path}: checkpoint format version {payload['format_version']} is newer than this "
                         f"library's {FORMAT_VERSION}; upgrade explorevla-rl")
    stored = payload.get("content_sha256")  # checkpoints written before the hash have none
    if stored is not None and stored != content_hash(payload):
        raise ValueError(f"{path}: the checkpoint's content differs from what was written (its SHA-256 "
                         "differs): the file was damaged or edited; delete it to start afresh")
    return payload


def load_training_state(path: str | os.PathLike, *, model: torch.nn.Module,
                        optimizer: torch.optim.Optimizer | None = None, normalizer: Any = None,
                        restore_rng: bool = True) -> dict[str, Any]:
    """Restore a checkpoint into ``model`` (and optimizer, normalizer, RNGs); return the payload dict."""
    payload = read_training_state(path)
    check_model_config(payload, model, source=str(path))
    load_trainable_state_dict(model, payload["trainable"], source=str(path))
    if optimizer is not None and payload["optimizer"] is not None:
        optimizer.load_state_dict(payload["optimizer"])
    if normalizer is not None and payload["normalizer"] is not None:
        normalizer.load_state_dict(payload["normalizer"])
    if restore_rng and payload["rng"] is not None:
        set_rng_state(payload["rng"])
    return payload

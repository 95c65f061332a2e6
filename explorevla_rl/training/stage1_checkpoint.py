"""Stage-1 trainer state (optimizer, scheduler, step) beside the model checkpoint: never a pickle, never torn.

A resumable stage-1 directory holds the model checkpoint (``model.safetensors`` + ``config.json``, see
`world_model.checkpoint`) and::

    trainer_state.safetensors   every tensor of the optimizer and scheduler state
    trainer_state.json          the rest as plain JSON, the step, and the SHA-256 of the three files above
                                (the manifest: written last, atomically)

Nothing here unpickles: tensors come from safetensors, everything else from JSON, so a crafted file can
at worst fail to load. The checkpoint is one unit: `read_trainer_state` checks the manifest's hashes
against the files on disk and the step recorded in ``config.json``, and refuses a directory where a kill
between two writes left files of different steps, naming the files and steps. A ``trainer_state.pt``
written by an older version (a pickle) is refused, not loaded.

Example:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> from explorevla_rl.training.stage1_checkpoint import read_trainer_state, write_trainer_state
    >>> out = Path(tempfile.mkdtemp())
    >>> _ = (out / "model.safetensors").write_bytes(b"weights"), (out / "config.json").write_text(
    ...     '{"extra": {"step": 3}}')
    >>> model = torch.nn.Linear(2, 1)
    >>> opt = torch.optim.AdamW(model.parameters(), lr=0.1)
    >>> model(torch.ones(1, 2)).sum().backward(); opt.step()
    >>> sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    >>> write_trainer_state(out, step=3, optimizer=opt.state_dict(), scheduler=sched.state_dict())
    >>> state = read_trainer_state(out)
    >>> saved = state["optimizer"]["state"][0]["exp_avg"]  # parameter 0's Adam moment
    >>> state["step"], torch.equal(saved, opt.state[model.weight]["exp_avg"])
    (3, True)
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from explorevla_rl.world_model.checkpoint import CONFIG, WEIGHTS, atomic_write_bytes

__all__ = [
    "LEGACY_TRAINER_STATE",
    "TRAINER_MANIFEST",
    "TRAINER_TENSORS",
    "has_trainer_state",
    "read_trainer_state",
    "write_trainer_state",
]

TRAINER_TENSORS = "trainer_state.safetensors"
TRAINER_MANIFEST = "trainer_state.json"
#: the pickle older versions wrote (refused: unpickling it could run code)
LEGACY_TRAINER_STATE = "trainer_state.pt"
FORMAT = "explorevla-rl/stage1-trainer-state"
FORMAT_VERSION = 1
#: the files whose hashes the manifest records, in write order
_UNIT = (WEIGHTS, CONFIG, TRAINER_TENSORS)
_TENSOR, _TUPLE, _ITEMS, _FLOAT = "__tensor__", "__tuple__", "__items__", "__float__"


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _body_hash(body: dict[str, Any]) -> str:
    """SHA-256 of the optimizer and scheduler entries of the manifest (an edit of them is caught)."""
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def _encode(value: Any, tensors: dict[str, torch.Tensor], where: str) -> Any:
    """``value`` as JSON values; each tensor goes to ``tensors`` under a fresh key and is referenced."""
    if isinstance(value, torch.Tensor):
        key = f"t{len(tensors)}"
        tensors[key] = value.detach().to("cpu").contiguous().clone()
        return {_TENSOR: key}
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else {_FLOAT: repr(value)}
    if isinstance(value, tuple):
        return {_TUPLE: [_encode(v, tensors, f"{where}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode(v, tensors, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        if all(isinstance(k, str) for k in value):
            return {k: _encode(v, tensors, f"{where}.{k}") for k, v in value.items()}
        return {_ITEMS: [[_encode(k, tensors, where), _encode(v, tensors, f"{where}[{k!r}]")]
                         for k, v in value.items()]}
    raise TypeError(
        f"trainer state {where} is a {type(value).__name__}, which a stage-1 trainer state cannot store "
        "(tensors, numbers, strings, lists, tuples and dicts only)"
    )


def _decode(value: Any, tensors: Mapping[str, torch.Tensor], source: Path) -> Any:
    if isinstance(value, list):
        return [_decode(v, tensors, source) for v in value]
    if not isinstance(value, dict):
        return value
    if set(value) == {_TENSOR}:
        key = value[_TENSOR]
        if key not in tensors:
            raise ValueError(f"{source / TRAINER_MANIFEST} refers to tensor {key!r}, which "
                             f"{source / TRAINER_TENSORS} does not hold: the trainer state is damaged")
        return tensors[key]
    if set(value) == {_TUPLE}:
        return tuple(_decode(v, tensors, source) for v in value[_TUPLE])
    if set(value) == {_FLOAT}:
        return float(value[_FLOAT])
    if set(value) == {_ITEMS}:
        return {_decode(k, tensors, source): _decode(v, tensors, source) for k, v in value[_ITEMS]}
    return {k: _decode(v, tensors, source) for k, v in value.items()}


def write_trainer_state(
    directory: str | os.PathLike, *, step: int, optimizer: Mapping, scheduler: Mapping
) -> None:
    """Write the trainer state of ``step`` beside the model checkpoint already saved in ``directory``.

    ``optimizer`` and ``scheduler`` are their ``state_dict()``. The tensors go to `TRAINER_TENSORS`,
    then the manifest (`TRAINER_MANIFEST`) with the hashes of the model files and the tensors, last.
    """
    out = Path(directory)
    tensors: dict[str, torch.Tensor] = {}
    body = {"optimizer": _encode(dict(optimizer), tensors, "optimizer"),
            "scheduler": _encode(dict(scheduler), tensors, "scheduler")}
    tmp = out / (TRAINER_TENSORS + ".tmp")
    save_file(tensors, str(tmp))
    os.replace(tmp, out / TRAINER_TENSORS)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "step": int(step),
        "sha256": {name: _sha256(out / name) for name in _UNIT},
        "body_sha256": _body_hash(body),
        **body,
    }
    atomic_write_bytes(out / TRAINER_MANIFEST, json.dumps(manifest, indent=1).encode())


def has_trainer_state(directory: str | os.PathLike) -> bool:
    """Whether ``directory`` holds a trainer state to resume from (or a legacy one to refuse)."""
    out = Path(directory)
    return (out / TRAINER_MANIFEST).is_file() or (out / LEGACY_TRAINER_STATE).is_file()


def _config_step(out: Path) -> int | None:
    try:
        step = json.loads((out / CONFIG).read_text()).get("extra", {}).get("step")
    except (OSError, ValueError, AttributeError):
        return None
    return step if isinstance(step, int) and not isinstance(step, bool) else None


def read_trainer_state(
    directory: str | os.PathLike, *, map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """``{"step", "optimizer", "scheduler"}`` of the stage-1 checkpoint in ``directory``, verified.

    Raises:
        ValueError: a legacy pickle (``trainer_state.pt``); a manifest that is not the format's JSON; a
            file whose hash differs from the manifest's (a kill between two writes, or an edit), or a
            ``config.json`` at another step: the message names the files and steps; an edited or malformed
            optimizer / scheduler entry; a damaged tensor file.
        FileNotFoundError: no trainer state (or a file of the unit missing).
    """
    out = Path(directory)
    manifest_path = out / TRAINER_MANIFEST
    restart = f"start again without resume (this overwrites {out}), or resume from a copy of a complete run"
    if not manifest_path.is_file():
        if (out / LEGACY_TRAINER_STATE).is_file():
            raise ValueError(
                f"{out / LEGACY_TRAINER_STATE} is a pickle written by an older version; it is not loaded, "
                f"since unpickling a file can run code. {restart}"
            )
        raise FileNotFoundError(f"no stage-1 trainer state in {out}: expected {TRAINER_MANIFEST}")
    try:
        manifest = json.loads(manifest_path.read_bytes())
    except (ValueError, UnicodeDecodeError, RecursionError) as err:
        raise ValueError(f"{manifest_path}: not valid JSON ({type(err).__name__}: {err}); {restart}") from err
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"{manifest_path}: not a stage-1 trainer state (format {FORMAT!r} expected)")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{manifest_path}: format_version {manifest.get('format_version')!r} is not "
                         f"supported (this library reads {FORMAT_VERSION})")
    step, hashes = manifest.get("step"), manifest.get("sha256")
    if not isinstance(step, int) or isinstance(step, bool) or not isinstance(hashes, dict):
        raise ValueError(f"{manifest_path}: its step and sha256 entries are missing or malformed")
    changed = []
    for name in _UNIT:
        path = out / name
        if not path.is_file():
            raise FileNotFoundError(f"{path} is missing from the stage-1 checkpoint; {restart}")
        if hashes.get(name) != _sha256(path):
            changed.append(name)
    config_step = _config_step(out)
    if changed or config_step != step:
        files = ", ".join(changed) if changed else "none"
        raise ValueError(
            f"the stage-1 checkpoint in {out} is not one unit: {TRAINER_MANIFEST} was written at step "
            f"{step}, {CONFIG} says step {config_step}, and the files changed since the manifest: "
            f"{files} (a run killed between writing the model and the trainer state, or an edited "
            f"file); resuming would mix steps. {restart}"
        )
    body = {"optimizer": manifest.get("optimizer"), "scheduler": manifest.get("scheduler")}
    if manifest.get("body_sha256") != _body_hash(body):
        raise ValueError(f"{manifest_path}: its optimizer and scheduler entries were edited since they were "
                         f"written (their SHA-256 differs); {restart}")
    try:
        tensors = load_file(str(out / TRAINER_TENSORS), device=str(map_location))
    except (SafetensorError, OSError, ValueError) as err:
        raise ValueError(
            f"{out / TRAINER_TENSORS}: not a readable safetensors file ({err}); {restart}"
        ) from err
    try:
        return {
            "step": step,
            "optimizer": _decode(body["optimizer"], tensors, out),
            "scheduler": _decode(body["scheduler"], tensors, out),
        }
    except (TypeError, ValueError, KeyError, AttributeError) as err:
        raise ValueError(
            f"{manifest_path}: the optimizer or scheduler state is malformed ({err}); {restart}"
        ) from err

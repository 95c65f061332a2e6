"""Seed checkpoints and oracles for fuzzing the checkpoint loaders (damaged, truncated and crafted files).

The documented contract of each loader, for a file that exists:

* `read_training_state` (GRPO ``last.pt``): returns the payload dict, or raises ``ValueError`` naming the
  file; a pickle of objects (a crafted file) is refused, never unpickled.
* `load_checkpoint` (stage-1 ``model.safetensors`` + ``config.json``): returns the model, or raises
  ``ValueError`` naming the damaged file or its directory; a config that does not describe the weights is
  refused before a model of its size is allocated.
* `read_trainer_state` (stage-1 ``trainer_state.safetensors`` + ``trainer_state.json``): returns the state,
  or raises ``ValueError`` naming the file; any change to a file of the checkpoint is caught by its hash.

Whatever the input, no loader may run code from it (a crafted payload would create ``marker``) or try to
allocate more than the memory limit allows (a ``MemoryError`` or an allocator error anywhere in the
exception chain is reported as a leak even when it was re-raised as a ``ValueError``).

Example:
    >>> import tempfile
    >>> seeds = checkpoint_seeds(tempfile.mkdtemp())
    >>> sorted(seeds.files)
    ['grpo', 'grpo_crafted', 'stage1_config', 'stage1_weights', 'trainer_json', 'trainer_tensors']
    >>> fuzz_checkpoint("stage1", seeds, "stage1_weights").label
    'returned (the file as written)'
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import torch
from world_model.conftest import tiny_config

from explorevla_rl.training.checkpoint import FORMAT, read_training_state, save_training_state
from explorevla_rl.training.stage1_checkpoint import read_trainer_state, write_trainer_state
from explorevla_rl.world_model.checkpoint import load_checkpoint, save_checkpoint
from explorevla_rl.world_model.model import UnifiedModel

from .harness import Outcome, leak


class Payload:
    """What a crafted checkpoint pickles: unpickling it creates ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


@dataclass(frozen=True)
class CheckpointSeeds:
    """Intact seed files (``files``: name -> path, ``data``: name -> bytes) and the payload's marker."""

    root: Path
    files: dict[str, Path]
    data: dict[str, bytes]
    marker: Path

    def restore(self) -> None:
        """Put every seed file back as written (and remove the marker)."""
        for name, path in self.files.items():
            path.write_bytes(self.data[name])
        self.marker.unlink(missing_ok=True)


def checkpoint_seeds(directory: str | Path) -> CheckpointSeeds:
    """A GRPO checkpoint (a tiny model's trainable parameters, AdamW state, RNG states), the same with a
    payload object added (crafted), and a stage-1 directory (tiny unified model + its trainer state)."""
    root = Path(directory)
    torch.manual_seed(0)
    stage1 = root / "stage1"
    model = UnifiedModel(tiny_config())
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    opt.step()
    sched.step()
    save_checkpoint(stage1, model, extra={"step": 3})
    write_trainer_state(stage1, step=3, optimizer=opt.state_dict(), scheduler=sched.state_dict())
    small = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Linear(8, 2))
    small_opt = torch.optim.AdamW(small.parameters(), lr=1e-3)
    grpo = save_training_state(root / "grpo" / "last.pt", model=small, optimizer=small_opt,
                               position={"step": 7}, config={"kl_coef": 0.01})
    marker = root / "marker"
    crafted = root / "grpo_crafted" / "last.pt"
    crafted.parent.mkdir(parents=True)
    torch.save({"format": FORMAT, "format_version": 1, "trainable": {}, "payload": Payload(marker)}, crafted)
    files = {
        "grpo": grpo,
        "grpo_crafted": crafted,
        "stage1_weights": stage1 / "model.safetensors",
        "stage1_config": stage1 / "config.json",
        "trainer_tensors": stage1 / "trainer_state.safetensors",
        "trainer_json": stage1 / "trainer_state.json",
    }
    return CheckpointSeeds(root, files, {k: p.read_bytes() for k, p in files.items()}, marker)


#: which seed files each loader reads, and how it is called
LOADERS = {
    "grpo": (("grpo", "grpo_crafted"), lambda seeds, name: read_training_state(seeds.files[name])),
    "stage1": (("stage1_weights", "stage1_config"), lambda seeds, _: load_checkpoint(seeds.root / "stage1")),
    "trainer_state": (
        ("trainer_tensors", "trainer_json", "stage1_weights", "stage1_config"),
        lambda seeds, _: read_trainer_state(seeds.root / "stage1"),
    ),
}


def _allocation_failure(err: BaseException) -> BaseException | None:
    """A MemoryError or allocator error in ``err``'s chain (a too-large allocation was tried)."""
    seen = set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        text = str(err)
        if isinstance(err, MemoryError) or "can't allocate memory" in text or "DefaultCPUAllocator" in text:
            return err
        err = err.__cause__ or err.__context__
    return None


def same(a: object, b: object) -> bool:
    """Equal values: tensors bit for bit (NaN equal to NaN), containers item by item, a model by its state."""
    if isinstance(a, torch.nn.Module) and isinstance(b, torch.nn.Module):
        return same(a.state_dict(), b.state_dict())
    if isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor):  # the bytes: NaN payloads included
        if a.dtype != b.dtype or a.shape != b.shape:
            return False
        as_bytes = [t.contiguous().reshape(-1).view(torch.uint8) for t in (a, b)]
        return torch.equal(*as_bytes)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:  # NaN
        return True
    return type(a) is type(b) and a == b


def _intact_value(target: str, seeds: CheckpointSeeds, name: str):
    key = (target, name)
    if key not in _INTACT:
        try:
            _INTACT[key] = LOADERS[target][1](seeds, name)
        except ValueError:  # the crafted seed: refused as written
            _INTACT[key] = _REFUSED
    return _INTACT[key]


_REFUSED = object()


_INTACT: dict[tuple, object] = {}


def fuzz_checkpoint(target: str, seeds: CheckpointSeeds, damaged_file: str) -> Outcome:
    """Run ``target``'s loader on the seed files as they are now (``damaged_file`` is the one changed).

    A load of changed bytes that returns data other than the intact file's is counted as "returned
    changed data (not detected)": not an exception, but a corruption the format does not catch."""
    path = seeds.files[damaged_file]
    intact = path.read_bytes() == seeds.data[damaged_file]
    if not intact:
        current = path.read_bytes()
        path.write_bytes(seeds.data[damaged_file])
        try:
            _intact_value(target, seeds, damaged_file)
        finally:
            path.write_bytes(current)
    try:
        value = LOADERS[target][1](seeds, damaged_file)
    except ValueError as err:
        if _allocation_failure(err) is not None:
            return leak(target, err, "an allocation over the memory limit was tried")
        if str(path.parent) not in str(err) and path.name not in str(err):
            return Outcome(target, "LEAK ValueError naming no file", f"message names no file: {err}")
        outcome = Outcome(target, "ValueError naming the file")
    except Exception as err:  # the fuzzer's job: report whatever escapes
        return leak(target, err)
    else:
        if intact:
            outcome = Outcome(target, "returned (the file as written)")
        elif same(value, _intact_value(target, seeds, damaged_file)):
            outcome = Outcome(target, "returned the data as written (a change the format ignores)")
        else:
            outcome = Outcome(target, "returned changed data (not detected)")
    if seeds.marker.exists():
        return Outcome(target, "LEAK ran code from the file", f"{path}: the payload created {seeds.marker}")
    return outcome


def copy_seeds(seeds: CheckpointSeeds, directory: str | Path) -> CheckpointSeeds:
    """The seeds copied under ``directory`` (one copy per worker or test)."""
    root = Path(directory)
    shutil.copytree(seeds.root, root, dirs_exist_ok=True)
    files = {name: root / path.relative_to(seeds.root) for name, path in seeds.files.items()}
    return CheckpointSeeds(root, files, dict(seeds.data), root / seeds.marker.relative_to(seeds.root))

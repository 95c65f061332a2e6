"""``torch.distributed`` for the training loops: init from the torchrun environment, collectives, rank 0.

Every function works in a plain single process too (``world_size == 1``, no process group): the
collectives return their input, `barrier` returns at once and `is_main` is True, so the loops call them
unconditionally.

* `distributed_session`: a context manager that, under ``torchrun`` (``WORLD_SIZE > 1`` in the
  environment), initialises the default process group (``backend="auto"``: NCCL when the run's device is
  CUDA, gloo on CPU), and destroys it on exit if it created it. An already initialised group (a caller's
  own ``init_process_group``) is used as it is.
* `info`: rank, world size and local rank of this process.
* `all_reduce`, `any_rank`, `broadcast_object`, `all_gather_rows`, `barrier`.

Example:
    >>> import torch
    >>> from explorevla_rl.distributed.process_group import all_reduce, any_rank, distributed_session
    >>> with distributed_session(device=torch.device("cpu")) as dist_info:
    ...     dist_info.world_size, dist_info.is_main, any_rank(False), all_reduce(torch.ones(2)).tolist()
    (1, True, False, [1.0, 1.0])
"""

from __future__ import annotations

import contextlib
import datetime
import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from tensordict import TensorDict, TensorDictBase

__all__ = ["BACKENDS", "DistInfo", "all_gather_rows", "all_reduce", "any_rank", "barrier", "broadcast_object",
           "distributed_session", "info", "is_main", "rank_device", "resolve_backend"]

BACKENDS = ("auto", "gloo", "nccl")
_REDUCE_OPS = {"sum": dist.ReduceOp.SUM, "max": dist.ReduceOp.MAX, "min": dist.ReduceOp.MIN}


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands: ``rank`` of ``world_size``, ``local_rank`` on its node, the backend.

    Example:
        >>> DistInfo().is_main, DistInfo(rank=1, world_size=2).is_main, DistInfo(world_size=2).enabled
        (True, False, True)
    """

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        """True on rank 0, which writes checkpoints, logs and summaries."""
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        """True when more than one process trains together."""
        return self.world_size > 1

    @property
    def shard(self) -> tuple[int, int]:
        """``(rank, world_size)``, as `explorevla_rl.envs.SceneReplayEnv` takes it."""
        return self.rank, self.world_size


def _initialized() -> bool:
    return dist.is_available() and dist.is_initialized()


def info() -> DistInfo:
    """This process's `DistInfo` (rank 0 of 1 when no process group is initialised)."""
    if not _initialized():
        return DistInfo()
    return DistInfo(rank=dist.get_rank(), world_size=dist.get_world_size(),
                    local_rank=int(os.environ.get("LOCAL_RANK", dist.get_rank())), backend=dist.get_backend())


def is_main() -> bool:
    """True on rank 0 (and in a single process)."""
    return info().is_main


def resolve_backend(backend: str, device: torch.device) -> str:
    """``"auto"`` -> ``"nccl"`` for a CUDA device, else ``"gloo"``; an explicit name is checked."""
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is not one of {BACKENDS}")
    if backend == "auto":
        return "nccl" if device.type == "cuda" else "gloo"
    if backend == "nccl" and device.type != "cuda":
        raise ValueError(f"backend='nccl' needs a CUDA device, the run's device is {device}; use "
                         "backend='gloo' (or 'auto') on CPU")
    return backend


def rank_device(device: torch.device, local_rank: int) -> torch.device:
    """The device of this rank: a CUDA device without an index becomes ``cuda:<local_rank>``."""
    if device.type == "cuda" and device.index is None:
        return torch.device("cuda", local_rank)
    return device


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError as err:
        raise ValueError(f"environment variable {name}={value!r} is not an integer; torchrun sets it, "
                         "unset it when not launching with torchrun") from err


@contextlib.contextmanager
def distributed_session(*, backend: str = "auto", device: torch.device | None = None,
                        timeout_s: float = 1800.0) -> Iterator[DistInfo]:
    """Join the torchrun job described by the environment for the duration of the block.

    ``WORLD_SIZE`` unset or 1: nothing is initialised (a single process). Otherwise ``RANK``,
    ``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT`` (set by ``torchrun``) must be there; the group is
    initialised with the resolved backend and destroyed when the block ends (only if this call created it).
    For NCCL the current CUDA device is set to ``cuda:<LOCAL_RANK>`` first.
    """
    device = torch.device("cpu") if device is None else device
    if _initialized():
        yield info()
        return
    world_size = _env_int("WORLD_SIZE", 1)
    if world_size <= 1:
        yield DistInfo()
        return
    missing = [name for name in ("RANK", "MASTER_ADDR", "MASTER_PORT") if not os.environ.get(name)]
    if missing:
        raise RuntimeError(f"WORLD_SIZE={world_size} but {missing} are not set; launch with "
                           "`torchrun --nproc_per_node=N -m explorevla_rl.cli ...` (it sets them) or unset "
                           "WORLD_SIZE for a single process")
    rank, local_rank = _env_int("RANK", 0), _env_int("LOCAL_RANK", 0)
    name = resolve_backend(backend, device)
    if name == "nccl":
        torch.cuda.set_device(rank_device(device, local_rank))
    dist.init_process_group(backend=name, rank=rank, world_size=world_size,
                            timeout=datetime.timedelta(seconds=timeout_s))
    try:
        yield DistInfo(rank=rank, world_size=world_size, local_rank=local_rank, backend=name)
    finally:
        dist.destroy_process_group()


# --------------------------------------------------------------------------------------------------
# Collectives (identity in a single process)
def _comm_device(tensor_device: torch.device) -> torch.device:
    """NCCL reduces CUDA tensors (a CPU tensor goes through this rank's current CUDA device); gloo is used
    with CPU tensors."""
    if dist.get_backend() != "nccl":
        return torch.device("cpu")
    if tensor_device.type == "cuda":
        return tensor_device
    return torch.device("cuda", torch.cuda.current_device())


def barrier() -> None:
    """Wait until every rank gets here (nothing in a single process)."""
    if _initialized() and dist.get_world_size() > 1:
        dist.barrier()


def all_reduce(tensor: torch.Tensor, op: str = "sum") -> torch.Tensor:
    """A reduced copy of ``tensor`` over all ranks (``op``: ``"sum"``, ``"max"`` or ``"min"``)."""
    if op not in _REDUCE_OPS:
        raise ValueError(f"op={op!r} is not one of {sorted(_REDUCE_OPS)}")
    if not _initialized() or dist.get_world_size() == 1:
        return tensor.clone()
    comm = tensor.detach().to(_comm_device(tensor.device), copy=True)
    dist.all_reduce(comm, op=_REDUCE_OPS[op])
    return comm.to(tensor.device)


def any_rank(flag: bool, *, device: torch.device | None = None) -> bool:
    """True on every rank when ``flag`` is True on at least one (a joint skip decision)."""
    if not _initialized() or dist.get_world_size() == 1:
        return bool(flag)
    device = torch.device("cpu") if device is None else device
    return bool(all_reduce(torch.tensor([float(bool(flag))], device=device), op="max").item() > 0)


def broadcast_object(obj: Any, *, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` on every rank (picklable objects; ``obj`` itself in a single process)."""
    if not _initialized() or dist.get_world_size() == 1:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def all_gather_rows(rows: TensorDictBase) -> TensorDictBase:
    """The rows of every rank, concatenated in rank order along the batch dimension (tensor entries).

    Every rank must hold the same keys with the same shapes. Non-tensor entries (the command text) are
    not gathered. In a single process: the tensor entries of ``rows`` as they are.

    Shapes:
        rows [n] on each of W ranks -> [W * n]
    """
    keys = sorted(rows.keys(include_nested=True, leaves_only=True, is_leaf=_is_tensor_leaf), key=str)
    keys = [k for k in keys if isinstance(rows.get(k), torch.Tensor)]
    if not _initialized() or dist.get_world_size() == 1:
        return rows.select(*keys)
    world = dist.get_world_size()
    out = {}
    for key in keys:
        value = rows.get(key)
        send = value.to(_comm_device(value.device))
        send = send.to(torch.uint8) if send.dtype == torch.bool else send.contiguous()
        parts = [torch.empty_like(send) for _ in range(world)]
        dist.all_gather(parts, send)
        joined = torch.cat(parts, dim=0)
        out[key] = (joined.bool() if value.dtype == torch.bool else joined).to(value.device)
    batch = [world * rows.batch_size[0], *rows.batch_size[1:]]
    return TensorDict(out, batch_size=batch, device=rows.device)


def _is_tensor_leaf(cls: type) -> bool:
    return not issubclass(cls, TensorDictBase)

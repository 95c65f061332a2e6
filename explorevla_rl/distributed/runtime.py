"""What a training loop needs from its processes, as one object: `Runtime` for one process, where every
collective is the identity, and `DistributedRuntime` for W ranks of a ``torch.distributed`` group.

The loop calls the same methods either way and never asks how many processes there are:

* ``is_main``: the process that evaluates, logs and writes checkpoints;
* `Runtime.gather_rows`, `Runtime.all_reduce`, `Runtime.any`, `Runtime.broadcast`, `Runtime.barrier`:
  the loop's own collectives (`DistributedRuntime` times each under the phase ``"comm"`` of the
  ``timer`` it is given, e.g. a `explorevla_rl.training.stopwatch.Stopwatch`'s ``phase``);
* `Runtime.data_parallel`: the loss as the function that gives the gradients of the whole minibatch
  (`DistributedDataParallel` averages them over the ranks);
* `Runtime.minibatch_rows`: this rank's share of a minibatch of whole groups;
* `Runtime.sampling_policy`: the actor sampling with per-step noise drawn for the whole batch, and under
  W ranks the env drawing the step's whole batch of scenes and keeping this rank's share
  (`explorevla_rl.distributed.step_draws`).

`runtime_for` picks the implementation from a `DistInfo` (what `distributed_session` yields).

Example:
    >>> import torch
    >>> from explorevla_rl.distributed import DistInfo, runtime_for
    >>> runtime = runtime_for(DistInfo(), device=torch.device("cpu"))
    >>> runtime.is_main, runtime.any(False), runtime.broadcast("rank 0's"), runtime.all_reduce(torch.ones(2))
    (True, False, "rank 0's", tensor([1., 1.]))
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from explorevla_rl.distributed import process_group
from explorevla_rl.distributed.functional import rank_minibatch_rows
from explorevla_rl.distributed.process_group import DistInfo
from explorevla_rl.distributed.step_draws import SharedNoisePolicy, StepShardSampler

__all__ = ["DistributedRuntime", "Runtime", "runtime_for"]

#: ``timer(phase)`` -> a context manager that adds the time spent inside it to ``phase``
PhaseTimer = Callable[[str], AbstractContextManager[Any]]


def _untimed(phase: str) -> AbstractContextManager[Any]:
    return contextlib.nullcontext()


class Runtime:
    """One process: rank 0 of 1, every collective returns its input and nothing is timed.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> runtime = Runtime()
        >>> rows = TensorDict({"x": torch.arange(4.0)}, batch_size=[4])
        >>> runtime.gather_rows(rows) is rows, runtime.minibatch_rows(torch.arange(4), group_size=2).tolist()
        (True, [0, 1, 2, 3])
        >>> loss = torch.nn.Identity()
        >>> runtime.data_parallel(loss) is loss, runtime.rank, runtime.world_size, runtime.enabled
        (True, 0, 1, False)
    """

    def __init__(self, *, info: DistInfo | None = None) -> None:
        self.info = DistInfo() if info is None else info

    @property
    def rank(self) -> int:
        return self.info.rank

    @property
    def world_size(self) -> int:
        return self.info.world_size

    @property
    def is_main(self) -> bool:
        """True on the process that evaluates, logs and writes checkpoints (rank 0)."""
        return self.info.is_main

    @property
    def enabled(self) -> bool:
        """True when more than one process trains together."""
        return self.info.enabled

    @property
    def shard(self) -> tuple[int, int]:
        """``(rank, world_size)``, as `explorevla_rl.envs.SceneReplayEnv` takes it."""
        return self.info.shard

    # ---- collectives: the identity in one process
    def all_reduce(self, tensor: torch.Tensor, op: str = "sum") -> torch.Tensor:
        """``tensor`` reduced over the ranks (``op``: ``"sum"``, ``"max"`` or ``"min"``); a copy."""
        return process_group.all_reduce(tensor, op=op)

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is True on at least one (a joint skip decision)."""
        return bool(flag)

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's ``obj`` on every rank (picklable)."""
        return obj

    def barrier(self) -> None:
        """Wait until every rank gets here."""

    def gather_rows(self, rows: TensorDictBase) -> TensorDictBase:
        """Every rank's rows in rank order; ``rows`` itself here.

        Shapes:
            rows [n] on each of W ranks -> [W * n]
        """
        return rows

    # ---- the model and the data
    def data_parallel(self, loss_module: nn.Module) -> Callable[[TensorDictBase], TensorDictBase]:
        """``loss_module`` as the function whose backward gives the whole minibatch's gradients."""
        return loss_module

    def minibatch_rows(self, index: torch.Tensor, *, group_size: int) -> torch.Tensor:
        """This rank's contiguous share of a minibatch of whole groups (`rank_minibatch_rows`).

        Shapes:
            index int64 [groups * G] -> [groups * G / world_size]
        """
        return rank_minibatch_rows(index, group_size=group_size, rank=self.rank, world_size=self.world_size)

    def sampling_policy(self, actor: nn.Module, *, env: Any, seed: int) -> SharedNoisePolicy:
        """``actor`` sampling with noise drawn for the step's whole batch (`SharedNoisePolicy`, which the loop
        seeds per step); under W ranks, ``env`` also draws the step's whole batch of scenes from ``seed``
        and keeps this rank's share (`StepShardSampler`). For collection in this process (collector
        workers seed their own draws)."""
        return SharedNoisePolicy(actor, rank=self.rank, world_size=self.world_size)


class _LossTerms(nn.Module):
    """The loss as a module returning a dict of tensors (what `DistributedDataParallel` wraps)."""

    def __init__(self, loss_module: nn.Module) -> None:
        super().__init__()
        self.loss_module = loss_module

    def forward(self, rows: TensorDictBase) -> dict[str, torch.Tensor]:
        return dict(self.loss_module(rows).items())


class DistributedRuntime(Runtime):
    """W ranks of the initialised default process group; the loop's collectives are timed under ``"comm"``.

    Args:
        info: this rank (`DistInfo` with ``world_size > 1``, as `distributed_session` yields it).
        device: the rank's device (joint decisions are reduced there).
        timer: ``timer("comm")`` times every collective (a `Stopwatch`'s ``phase``); none by default.

    Example:
        >>> import torch
        >>> runtime = DistributedRuntime(info=DistInfo(rank=1, world_size=2), device=torch.device("cpu"))
        >>> runtime.is_main, runtime.enabled, runtime.minibatch_rows(torch.arange(8), group_size=2).tolist()
        (False, True, [4, 5, 6, 7])
    """

    def __init__(self, *, info: DistInfo, device: torch.device, timer: PhaseTimer | None = None) -> None:
        if not info.enabled:
            raise ValueError(f"DistributedRuntime needs world_size > 1, got {info}; use Runtime() for one "
                             "process (runtime_for picks it)")
        super().__init__(info=info)
        self.device = device
        self._timed = _untimed if timer is None else timer

    def all_reduce(self, tensor: torch.Tensor, op: str = "sum") -> torch.Tensor:
        with self._timed("comm"):
            return process_group.all_reduce(tensor, op=op)

    def any(self, flag: bool) -> bool:
        with self._timed("comm"):
            return process_group.any_rank(flag, device=self.device)

    def broadcast(self, obj: Any) -> Any:
        with self._timed("comm"):
            return process_group.broadcast_object(obj)

    def barrier(self) -> None:
        with self._timed("comm"):
            process_group.barrier()

    def gather_rows(self, rows: TensorDictBase) -> TensorDictBase:
        with self._timed("comm"):
            return process_group.all_gather_rows(rows)

    def data_parallel(self, loss_module: nn.Module) -> Callable[[TensorDictBase], TensorDictBase]:
        ddp = nn.parallel.DistributedDataParallel(_LossTerms(loss_module), find_unused_parameters=True,
                                                  forward_sync_buffers=False)

        def loss_fn(rows: TensorDictBase) -> TensorDictBase:
            return TensorDict(ddp(rows), batch_size=[])  # backward averages the gradients over the ranks

        return loss_fn

    def sampling_policy(self, actor: nn.Module, *, env: Any, seed: int) -> SharedNoisePolicy:
        env.sampler = StepShardSampler(len(env.source), batch_size=env.num_scenes, rank=self.rank,
                                       world_size=self.world_size, seed=seed)
        return super().sampling_policy(actor, env=env, seed=seed)


def runtime_for(info: DistInfo, *, device: torch.device, timer: PhaseTimer | None = None) -> Runtime:
    """`Runtime` for one process, `DistributedRuntime` for several (``timer`` times their collectives)."""
    if not info.enabled:
        return Runtime(info=info)
    return DistributedRuntime(info=info, device=device, timer=timer)

"""Data-parallel training on ``torch.distributed``: process group, rank shares, shared per-step draws, and the
runtime object through which a training loop reaches them (`Runtime` in one process).

See docs/distributed.md for launching with ``torchrun`` on one node or several.
"""

from explorevla_rl.distributed.functional import combine_ess, rank_minibatch_rows, shard_bounds, split_seed
from explorevla_rl.distributed.process_group import (
    DistInfo,
    all_gather_rows,
    all_reduce,
    any_rank,
    barrier,
    broadcast_object,
    distributed_session,
    info,
    is_main,
    rank_device,
    resolve_backend,
)
from explorevla_rl.distributed.runtime import DistributedRuntime, Runtime, runtime_for
from explorevla_rl.distributed.step_draws import SharedNoisePolicy, StepShardSampler

__all__ = ["DistInfo", "DistributedRuntime", "Runtime", "SharedNoisePolicy", "StepShardSampler",
           "all_gather_rows", "all_reduce", "any_rank", "barrier", "broadcast_object", "combine_ess",
           "distributed_session", "info", "is_main", "rank_device", "rank_minibatch_rows", "resolve_backend",
           "runtime_for", "shard_bounds", "split_seed"]

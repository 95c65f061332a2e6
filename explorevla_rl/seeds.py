"""Seeds derived from a run's seed by a fixed stride: ``(seed * SEED_STRIDE + offset) mod 2**62``.

One stride for every use (a GRPO step's scene draw, a stage-1 step's batch draw, a collector worker's
scene draw, an evaluation batch's best-of-N draw), so that the derived seeds of two runs whose seeds
differ never coincide for offsets below the stride. Independent streams *within* one derived seed come
from `explorevla_rl.distributed.split_seed` (splitmix64).

Example:
    >>> from explorevla_rl.seeds import SEED_STRIDE, offset_seed
    >>> offset_seed(2, 5) == 2 * SEED_STRIDE + 5
    True
    >>> offset_seed(0, 1) != offset_seed(1, 0)
    True
"""

from __future__ import annotations

__all__ = ["SEED_STRIDE", "offset_seed"]

#: a prime larger than any offset the library adds (step numbers, scene indices, worker numbers)
SEED_STRIDE = 1_000_003


def offset_seed(seed: int, offset: int) -> int:
    """``(seed * SEED_STRIDE + offset) mod 2**62``: a seed for use ``offset`` of the run seeded ``seed``.

    The result is a non-negative int below ``2**62`` (a valid ``torch.Generator.manual_seed``); for
    ``seed >= 0`` and ``seed * SEED_STRIDE + offset < 2**62`` it is ``seed * SEED_STRIDE + offset`` itself.
    """
    return (int(seed) * SEED_STRIDE + int(offset)) % (2**62)

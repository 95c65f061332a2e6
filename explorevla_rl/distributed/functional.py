"""Pure maths of the data-parallel split: which rows a rank owns, derived seeds, cross-rank ESS.

Nothing here talks to ``torch.distributed``; `explorevla_rl.distributed.process_group` does.

Example:
    >>> from explorevla_rl.distributed.functional import shard_bounds, split_seed
    >>> shard_bounds(8, rank=1, world_size=2)
    (4, 8)
    >>> split_seed(0, 1) != split_seed(0, 2) != split_seed(1, 1)
    True
"""

from __future__ import annotations

import torch

_MASK64 = (1 << 64) - 1


def shard_bounds(num_items: int, *, rank: int, world_size: int, what: str = "rows") -> tuple[int, int]:
    """``[start, stop)`` of rank ``rank``'s contiguous share of ``num_items`` (equal shares).

    Rank r owns items ``[r * n / W, (r + 1) * n / W)``, so concatenating the shares in rank order gives
    back ``0 .. n - 1`` in order (what makes a W-rank run see the batch of a one-process run).
    """
    if not isinstance(world_size, int) or world_size < 1:
        raise ValueError(f"world_size must be an int >= 1, got {world_size!r}")
    if not 0 <= rank < world_size:
        raise ValueError(f"rank must be in [0, world_size={world_size}), got {rank!r}")
    if num_items % world_size:
        raise ValueError(f"{num_items} {what} cannot be split evenly over world_size={world_size} ranks; "
                         f"use a number of {what} divisible by {world_size} or another number of processes")
    share = num_items // world_size
    return rank * share, (rank + 1) * share


def rank_minibatch_rows(index: torch.Tensor, *, group_size: int, rank: int, world_size: int) -> torch.Tensor:
    """Rank ``rank``'s rows of one minibatch of whole groups: its contiguous share of the groups.

    With equal shares, the mean of the ranks' minibatch-mean losses (what DDP's gradient average
    differentiates) equals the mean loss over the whole minibatch.

    Shapes:
        index int64 [groups * G] (rows of whole adjacent groups) -> [groups * G / world_size]
    """
    if index.numel() % group_size:
        raise ValueError(f"a minibatch of {index.numel()} rows is not made of whole groups of "
                         f"group_size={group_size}")
    groups = index.reshape(-1, group_size)  # [groups, G]
    start, stop = shard_bounds(groups.shape[0], rank=rank, world_size=world_size, what="groups per minibatch")
    return groups[start:stop].reshape(-1)  # [groups / W * G]


def split_seed(seed: int, stream: int) -> int:
    """A seed for an independent random stream ``stream`` derived from ``seed`` (splitmix64), < 2**62.

    Two generators seeded with equal integers draw identical streams; deriving one seed per use (scene
    draw, sampling noise, minibatch order) keeps those streams unrelated.
    """
    z = (int(seed) * 0x9E3779B97F4A7C15 + int(stream) * 0xBF58476D1CE4E5B9 + 0x94D049BB133111EB) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return (z ^ (z >> 31)) % (2**62)


def combine_ess(ratio_mean: torch.Tensor, ess: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """The normalised effective sample size of the union of shards, from each shard's mean ratio and ESS.

    A shard of ``n`` ratios ``w`` with mean ``m`` and ``ess = (sum w)^2 / (n sum w^2)`` has ``sum w = n m``
    and ``sum w^2 = n m^2 / ess``; the union's ESS is ``(sum n m)^2 / (sum n * sum n m^2 / ess)``.

    Shapes:
        ratio_mean [W], ess [W], rows [W] -> scalar

    Example:
        >>> import torch
        >>> w = torch.tensor([1.0, 2.0, 0.5, 4.0])
        >>> whole = w.sum() ** 2 / (4 * (w ** 2).sum())
        >>> parts = [w[:2], w[2:]]
        >>> m = torch.stack([p.mean() for p in parts]); e = torch.stack([p.sum() ** 2 / (2 * (p ** 2).sum())
        ...                                                                  for p in parts])
        >>> bool(torch.isclose(combine_ess(m, e, torch.tensor([2.0, 2.0])), whole))
        True
    """
    rows = rows.to(ratio_mean.dtype)
    sum_w = (rows * ratio_mean).sum()
    sum_w2 = (rows * ratio_mean.square() / ess).sum()
    return sum_w.square() / (rows.sum() * sum_w2)

"""Which scenes each reset draws: random (training) or one sequential walk (evaluation), sharded.

Sharding splits the scene indices ``0 .. n-1`` round-robin over ``world_size * num_workers`` shards;
shard ``rank * num_workers + worker`` owns indices ``i`` with ``i % count == index``. So distributed
ranks and the env workers of each rank (``ParallelEnv``, multi-process collectors) never draw the same
scene, and a sequential walk over all shards scores every scene exactly once.

Example:
    >>> from explorevla_rl.envs.sampling import SequentialSampler, Shard
    >>> shard = Shard(rank=1, world_size=2)
    >>> shard.indices(5).tolist()
    [1, 3]
    >>> sampler = SequentialSampler(5, batch_size=2, shard=Shard(rank=0, world_size=2))
    >>> sampler.sample()
    (tensor([0, 2]), tensor([False, False]))
    >>> sampler.sample()
    (tensor([4, 4]), tensor([False,  True]))
    >>> sampler.exhausted
    True
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import torch


class ScenesExhausted(RuntimeError):  # noqa: N818 (an end-of-data signal, like StopIteration)
    """Raised when a sequential walk is asked for more scenes after it has drawn all of its shard.

    Example:
        >>> sampler = SequentialSampler(3, batch_size=2)
        >>> sampler.sample()[0].tolist(), sampler.sample()[0].tolist(), sampler.exhausted
        ([0, 1], [2, 2], True)
        >>> sampler.sample()
        Traceback (most recent call last):
        ...
        explorevla_rl.envs.sampling.ScenesExhausted: the sequential walk over shard 0 of 1 (3 of 3 scenes) ...
        >>> issubclass(ScenesExhausted, RuntimeError)
        True
    """


@dataclass(frozen=True)
class Shard:
    """One slice of the scene indices: a distributed ``rank`` of ``world_size``, and an env ``worker``.

    Example:
        >>> Shard(rank=1, world_size=2, worker=1, num_workers=3).index, Shard(1, 2, 1, 3).count
        (4, 6)
    """

    rank: int = 0
    world_size: int = 1
    worker: int = 0
    num_workers: int = 1

    def __post_init__(self) -> None:
        for name, value in (("world_size", self.world_size), ("num_workers", self.num_workers)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"Shard.{name} must be an int >= 1, got {value!r}")
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"Shard.rank must be in [0, world_size={self.world_size}), got {self.rank!r}")
        if not 0 <= self.worker < self.num_workers:
            raise ValueError(f"Shard.worker must be in [0, num_workers={self.num_workers}), "
                             f"got {self.worker!r}")

    @property
    def index(self) -> int:
        """This shard's position among all ``count`` shards."""
        return self.rank * self.num_workers + self.worker

    @property
    def count(self) -> int:
        """The number of shards (``world_size * num_workers``)."""
        return self.world_size * self.num_workers

    def indices(self, num_items: int) -> torch.Tensor:
        """The scene indices this shard owns, int64 ``[n_shard]`` (none when ``index >= num_items``)."""
        if self.index >= num_items:  # more shards than scenes: this one owns nothing
            return torch.zeros(0, dtype=torch.int64)
        return torch.arange(self.index, num_items, self.count, dtype=torch.int64)

    @classmethod
    def from_arg(cls, shard: Shard | tuple[int, ...] | None) -> Shard:
        """Accept ``None`` (everything), a `Shard`, ``(rank, world_size)`` or
        ``(rank, world_size, worker, num_workers)``."""
        if shard is None:
            return cls()
        if isinstance(shard, Shard):
            return shard
        if isinstance(shard, tuple | list) and len(shard) in (2, 4):
            return cls(*(int(v) for v in shard))
        raise TypeError(f"shard must be None, a Shard, (rank, world_size) or (rank, world_size, worker, "
                        f"num_workers); got {shard!r}")

    @classmethod
    def from_distributed(cls, *, worker: int = 0, num_workers: int = 1) -> Shard:
        """The shard of this process's ``torch.distributed`` rank (rank 0 of 1 when not initialised)."""
        dist = torch.distributed
        if dist.is_available() and dist.is_initialized():
            return cls(dist.get_rank(), dist.get_world_size(), worker, num_workers)
        return cls(0, 1, worker, num_workers)


class SceneSampler(abc.ABC):
    """Base class: draws ``batch_size`` scene indices per call from the indices of one `Shard`.

    ``sample()`` returns ``(indices int64 [batch_size], padding bool [batch_size])``; ``padding`` marks
    rows that only fill a batch (the end of a sequential walk) and must not be counted.

    Example:
        >>> sampler = make_sampler("sequential", 5, batch_size=2, shard=(1, 2))  # as `SceneReplayEnv` does
        >>> isinstance(sampler, SceneSampler), sampler.indices.tolist()
        (True, [1, 3])
        >>> sampler.sample(), sampler.exhausted
        ((tensor([1, 3]), tensor([False, False])), True)
        >>> make_sampler("random", 5, batch_size=0)
        Traceback (most recent call last):
        ...
        ValueError: batch_size must be an int >= 1, got 0
    """

    def __init__(self, num_items: int, *, batch_size: int, shard: Shard | tuple[int, ...] | None = None,
                 seed: int | None = None) -> None:
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
        self.num_items = int(num_items)
        self.batch_size = batch_size
        self.shard = Shard.from_arg(shard)
        self.indices = self.shard.indices(self.num_items)  # [n_shard]
        self.generator = torch.Generator()
        self.set_seed(seed)

    def set_seed(self, seed: int | None) -> None:
        """Seed the draw (``None``: a fresh random seed)."""
        if seed is None:
            self.generator.seed()
        else:
            self.generator.manual_seed(int(seed))

    @abc.abstractmethod
    def sample(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The next ``(indices int64 [batch_size], padding bool [batch_size])``."""

    @property
    def exhausted(self) -> bool:
        """True when no further ``sample()`` can be served (only a sequential walk ends)."""
        return False


class RandomSampler(SceneSampler):
    """Endless draws: the shard is shuffled, walked, and reshuffled when used up (epochs, no repeats
    inside an epoch). Seeded draws are reproducible.

    Example:
        >>> a = RandomSampler(10, batch_size=3, seed=0)
        >>> b = RandomSampler(10, batch_size=3, seed=0)
        >>> torch.equal(a.sample()[0], b.sample()[0])
        True
        >>> s = RandomSampler(6, batch_size=3, seed=1)
        >>> sorted(torch.cat([s.sample()[0], s.sample()[0]]).tolist())  # one epoch: every scene once
        [0, 1, 2, 3, 4, 5]
    """

    def __init__(self, num_items: int, *, batch_size: int, shard: Shard | tuple[int, ...] | None = None,
                 seed: int | None = None) -> None:
        super().__init__(num_items, batch_size=batch_size, shard=shard, seed=seed)
        if self.indices.numel() == 0:
            raise ValueError(f"shard {self.shard.index} of {self.shard.count} owns no scenes: the dataset "
                             f"has only {self.num_items}; use fewer workers/ranks or more scenes")

    def set_seed(self, seed: int | None) -> None:
        super().set_seed(seed)
        self._order = torch.empty(0, dtype=torch.int64)
        self.epoch = 0

    def sample(self) -> tuple[torch.Tensor, torch.Tensor]:
        out = []
        needed = self.batch_size
        while needed:
            if self._order.numel() == 0:
                perm = torch.randperm(self.indices.numel(), generator=self.generator)
                self._order = self.indices[perm]
                self.epoch += 1
            take = self._order[:needed]
            self._order = self._order[needed:]
            out.append(take)
            needed -= take.numel()
        return torch.cat(out), torch.zeros(self.batch_size, dtype=torch.bool)


class SequentialSampler(SceneSampler):
    """One walk over the shard in index order; the last batch is padded by repeating the shard's last
    scene (``padding`` True); the next ``sample()`` raises `ScenesExhausted` until ``restart()``.

    Example:
        >>> s = SequentialSampler(3, batch_size=2)
        >>> [s.sample()[0].tolist() for _ in range(2)], s.exhausted, s.remaining
        ([[0, 1], [2, 2]], True, 0)
    """

    def set_seed(self, seed: int | None) -> None:
        super().set_seed(seed)
        if not hasattr(self, "position"):
            self.position = 0

    def restart(self) -> None:
        """Start the walk again from the first scene of the shard."""
        self.position = 0

    @property
    def remaining(self) -> int:
        """Scenes of the shard not drawn yet."""
        return max(self.indices.numel() - self.position, 0)

    @property
    def exhausted(self) -> bool:
        return self.remaining == 0

    def sample(self) -> tuple[torch.Tensor, torch.Tensor]:
        if self.exhausted:
            raise ScenesExhausted(f"the sequential walk over shard {self.shard.index} of {self.shard.count} "
                                  f"({self.indices.numel()} of {self.num_items} scenes) is complete; check "
                                  "`env.exhausted` before resetting, or call `env.restart_sampling()`")
        take = self.indices[self.position:self.position + self.batch_size]
        self.position += take.numel()
        padding = torch.zeros(self.batch_size, dtype=torch.bool)
        if take.numel() < self.batch_size:
            padding[take.numel():] = True
            take = torch.cat([take, take[-1:].expand(self.batch_size - take.numel())])
        return take, padding


def make_sampler(kind: str, num_items: int, *, batch_size: int, shard: Shard | tuple[int, ...] | None = None,
                 seed: int | None = None) -> SceneSampler:
    """``"random"`` -> `RandomSampler`, ``"sequential"`` -> `SequentialSampler`."""
    classes = {"random": RandomSampler, "sequential": SequentialSampler}
    if kind not in classes:
        raise ValueError(f"sampling must be one of {sorted(classes)}, got {kind!r}")
    return classes[kind](num_items, batch_size=batch_size, shard=shard, seed=seed)

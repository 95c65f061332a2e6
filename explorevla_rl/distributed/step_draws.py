"""Per-step draws that do not depend on the number of processes: the step's scenes and sampling noise.

A W-rank run sees exactly the batch of a one-process run when every rank draws the step's *whole* batch
from the step's seed (the same on every rank) and keeps its contiguous share (`shard_bounds`):

* `StepShardSampler`: the env's scene draw. The step's ``W * B`` scenes are drawn as one process drawing
  ``W * B`` would (`explorevla_rl.envs.sampling.RandomSampler` over every scene); rank r keeps scenes
  ``[r B, (r + 1) B)``. No scene is scored twice in a step, groups never split, and rank 0 of 1 draws
  what ``RandomSampler`` draws.
* `SharedNoisePolicy`: samples the trajectory actor's distribution with standard-normal noise drawn for
  the step's whole batch (``[W * n, K]``) from a generator seeded per step, of which rank r uses its rows.
  The noise no longer comes from the global torch RNG, so evaluation or any other use of that RNG
  (which may differ between ranks) never changes the training samples.

Example:
    >>> from explorevla_rl.distributed.step_draws import StepShardSampler
    >>> one = StepShardSampler(10, batch_size=4, rank=0, world_size=1, seed=3)
    >>> halves = [StepShardSampler(10, batch_size=2, rank=r, world_size=2, seed=3) for r in (0, 1)]
    >>> one.sample()[0].tolist() == halves[0].sample()[0].tolist() + halves[1].sample()[0].tolist()
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type

from explorevla_rl import schema
from explorevla_rl.distributed.functional import shard_bounds
from explorevla_rl.envs.sampling import RandomSampler, Shard
from explorevla_rl.policies.distribution import action_from_noise, noise_shape_of

__all__ = ["SharedNoisePolicy", "StepShardSampler"]


class StepShardSampler(RandomSampler):
    """Rank ``rank``'s share of a `RandomSampler` draw of ``world_size * batch_size`` scenes.

    ``shard`` is ``Shard(rank, world_size)`` (the env numbers groups with it, so group ids stay unique
    across ranks); the draw itself is over every scene, with the same generator state on every rank.

    Example:
        >>> s = StepShardSampler(6, batch_size=3, rank=1, world_size=2, seed=0)
        >>> s.shard.index, s.sample()[0].numel()
        (1, 3)
    """

    def __init__(self, num_items: int, *, batch_size: int, rank: int, world_size: int,
                 seed: int | None = None) -> None:
        super().__init__(num_items, batch_size=world_size * batch_size, shard=None, seed=seed)
        self.local_batch_size = batch_size
        self.start, self.stop = shard_bounds(world_size * batch_size, rank=rank, world_size=world_size,
                                             what="scenes per step")
        self.shard = Shard(rank, world_size)

    def sample(self) -> tuple[torch.Tensor, torch.Tensor]:
        index, padding = super().sample()  # [W * B]
        return index[self.start:self.stop], padding[self.start:self.stop]  # [B]


class SharedNoisePolicy(TensorDictModuleBase):
    """A trajectory actor that samples with per-step noise shared by all ranks (sliced by rank).

    ``action = dist.from_noise(eps)`` (the actor's noise model) with ``eps`` rows ``[r n, (r + 1) n)`` of
    a standard-normal ``[W * n, K]`` draw from a generator seeded with ``set_seed(seed)`` (the loop seeds it
    per step);
    ``action_log_prob`` is the actor distribution's log-density of that action. Outside
    ``ExplorationType.RANDOM`` it returns the mean, like the actor. Keys are the actor's.

    Args:
        actor: a `explorevla_rl.policies.make_trajectory_actor` ``ProbabilisticActor``.
        rank, world_size: this process's share of the step's rows.

    Example:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> from explorevla_rl.policies import make_trajectory_actor
        >>> class Planner(nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.head = nn.Linear(8, 24)
        ...     def plan(self, image, state, command):
        ...         return self.head(state).view(-1, 8, 3), torch.zeros(state.shape[0], 8, 3)
        >>> actor = make_trajectory_actor(Planner())
        >>> td = TensorDict({("observation", "image"): torch.zeros(4, 2, 3, 8, 8, dtype=torch.uint8),
        ...                  ("observation", "state"): torch.randn(4, 8),
        ...                  ("observation", "command"): torch.ones(4, dtype=torch.int64)}, batch_size=[4])
        >>> whole, half = SharedNoisePolicy(actor), SharedNoisePolicy(actor, rank=1, world_size=2)
        >>> whole.set_seed(5); half.set_seed(5)
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     a = whole(td.clone())["action"]; b = half(td[2:].clone())["action"]
        >>> torch.allclose(a[2:], b)
        True
    """

    def __init__(self, actor: TensorDictModuleBase, *, rank: int = 0, world_size: int = 1) -> None:
        super().__init__()
        if not callable(getattr(actor, "get_dist", None)) or len(getattr(actor, "module", ())) != 2:
            raise TypeError(f"SharedNoisePolicy needs the ProbabilisticActor of make_trajectory_actor (a "
                            f"parameter module then a probabilistic module), got {type(actor).__name__}")
        shard_bounds(world_size, rank=rank, world_size=world_size)  # checks rank and world_size
        self.actor = actor
        self.rank, self.world_size = rank, world_size
        self.in_keys = list(actor.in_keys)
        self.out_keys = list(actor.out_keys)
        self._seed = 0
        self._generators: dict[torch.device, torch.Generator] = {}

    def set_seed(self, seed: int) -> None:
        """Seed the next calls' noise (the loop calls this once per step, the same seed on every rank)."""
        self._seed = int(seed)
        self._generators.clear()

    def _generator(self, device: torch.device) -> torch.Generator:
        if device not in self._generators:
            self._generators[device] = torch.Generator(device=device).manual_seed(self._seed)
        return self._generators[device]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        params, prob = self.actor.module[0], self.actor.module[1]
        tensordict = params(tensordict)  # writes loc, scale [*R, P, 3]
        dist = prob.get_dist(tensordict)  # a TrajectoryDistribution, or a user's Independent(Normal)
        # a TrajectoryDistribution turns standard-normal noise into trajectories itself; a plain Gaussian
        # is loc + scale * noise
        noise_shape = noise_shape_of(dist)
        loc = dist.mean
        if exploration_type() in (ExplorationType.RANDOM, None):
            rows = tensordict.batch_size.numel()
            start, stop = self.rank * rows, (self.rank + 1) * rows
            eps = torch.randn((self.world_size * rows, *noise_shape), dtype=loc.dtype, device=loc.device,
                              generator=self._generator(loc.device))  # [W n, K]
            eps = eps[start:stop].reshape(*dist.batch_shape, *noise_shape)
            action = action_from_noise(dist, eps)
        else:
            action = loc
        action = action.detach()
        tensordict.set(schema.ACTION_KEY, action)
        tensordict.set(schema.ACTION_LOG_PROB_KEY, dist.log_prob(action))
        return tensordict

import contextlib

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from explorevla_rl.distributed import DistInfo, DistributedRuntime, Runtime, SharedNoisePolicy, runtime_for
from explorevla_rl.distributed.step_draws import StepShardSampler
from explorevla_rl.policies import make_trajectory_actor


class Planner(nn.Module):
    def __init__(self):
        super().__init__()
        self.head = nn.Linear(8, 24)

    def plan(self, image, state, command):
        return self.head(state).view(-1, 8, 3), torch.zeros(state.shape[0], 8, 3)


class _Env:
    """What `Runtime.sampling_policy` reads and writes of a `SceneReplayEnv`."""

    def __init__(self, num_items: int, num_scenes: int):
        self.source, self.num_scenes, self.sampler = range(num_items), num_scenes, "the env's own"


def test_runtime_for_picks_the_implementation():
    assert type(runtime_for(DistInfo(), device=torch.device("cpu"))) is Runtime
    runtime = runtime_for(DistInfo(rank=1, world_size=2), device=torch.device("cpu"))
    assert isinstance(runtime, DistributedRuntime)
    assert (runtime.rank, runtime.world_size, runtime.is_main, runtime.enabled, runtime.shard) == (
        1, 2, False, True, (1, 2))


def test_one_process_collectives_are_the_identity():
    runtime = Runtime()
    rows = TensorDict({"x": torch.arange(4.0), "command_text": "keep lane"}, batch_size=[4])
    assert runtime.gather_rows(rows) is rows  # nothing selected or copied
    value = torch.tensor([1.0, 3.0])
    reduced = runtime.all_reduce(value, op="max")
    assert torch.equal(reduced, value) and reduced is not value
    assert runtime.any(True) and not runtime.any(False)
    payload = {"pdms": 0.5}
    assert runtime.broadcast(payload) is payload
    assert runtime.barrier() is None
    loss = nn.Identity()
    assert runtime.data_parallel(loss) is loss
    assert (runtime.rank, runtime.world_size, runtime.is_main, runtime.enabled) == (0, 1, True, False)


def test_minibatch_rows_are_the_ranks_share_of_whole_groups():
    index = torch.tensor([4, 5, 0, 1, 6, 7, 2, 3])  # 4 groups of G=2
    assert torch.equal(Runtime().minibatch_rows(index, group_size=2), index)
    shares = [DistributedRuntime(info=DistInfo(rank=r, world_size=2), device=torch.device("cpu"))
              .minibatch_rows(index, group_size=2).tolist() for r in (0, 1)]
    assert shares == [[4, 5, 0, 1], [6, 7, 2, 3]]
    with pytest.raises(ValueError, match="not made of whole groups of group_size=3"):
        Runtime().minibatch_rows(index, group_size=3)


def test_distributed_runtime_times_every_collective_under_comm():
    phases = []

    def timer(phase):
        phases.append(phase)
        return contextlib.nullcontext()

    # no process group is initialised, so the collectives return their input: only the timing is seen
    runtime = DistributedRuntime(info=DistInfo(rank=0, world_size=2), device=torch.device("cpu"), timer=timer)
    rows = TensorDict({"x": torch.arange(2.0)}, batch_size=[2])
    runtime.gather_rows(rows)
    runtime.all_reduce(torch.ones(1))
    runtime.any(False)
    runtime.broadcast(None)
    runtime.barrier()
    assert phases == ["comm"] * 5


def test_distributed_runtime_refuses_one_process():
    with pytest.raises(ValueError, match=r"needs world_size > 1.*use Runtime\(\)"):
        DistributedRuntime(info=DistInfo(), device=torch.device("cpu"))


def test_sampling_policy_shares_noise_and_under_ranks_the_scene_draw():
    actor = make_trajectory_actor(Planner())
    env = _Env(num_items=10, num_scenes=3)
    policy = Runtime().sampling_policy(actor, env=env, seed=5)
    assert isinstance(policy, SharedNoisePolicy) and (policy.rank, policy.world_size) == (0, 1)
    assert env.sampler == "the env's own"  # one process keeps the env's draw
    runtime = DistributedRuntime(info=DistInfo(rank=1, world_size=2), device=torch.device("cpu"))
    policy = runtime.sampling_policy(actor, env=env, seed=5)
    assert (policy.rank, policy.world_size) == (1, 2)
    assert isinstance(env.sampler, StepShardSampler)
    whole = StepShardSampler(10, batch_size=6, rank=0, world_size=1, seed=5).sample()[0]
    assert torch.equal(env.sampler.sample()[0], whole[3:])  # rank 1's half of the whole step's draw

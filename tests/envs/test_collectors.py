"""The env under TorchRL's batched envs and collectors (worker processes: kept tiny)."""

import functools

import pytest
import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import ParallelEnv

from envs.factories import NegL2ToExpert, tiny_scenes
from explorevla_rl import schema
from explorevla_rl.envs import SceneReplayEnv
from explorevla_rl.envs.baseline_policies import ConstantVelocityPolicy, ExpertPolicy
from explorevla_rl.rewards import RewardModule


def env_factory(**kwargs):
    return functools.partial(SceneReplayEnv, tiny_scenes(5), reward=RewardModule([NegL2ToExpert()]),
                             num_scenes=1, group_size=2, **kwargs)


def test_parallel_env_workers_draw_disjoint_shards():
    # fork keeps this test at ~1 s on 2 cores; the spawn path (pickled factories) is covered below
    env = ParallelEnv(2, env_factory(), create_env_kwargs=[{"shard": (0, 2)}, {"shard": (1, 2)}],
                      mp_start_method="fork")
    try:
        env.set_seed(0)
        data = env.rollout(3, ConstantVelocityPolicy(), break_when_any_done=False)
    finally:
        env.close()
    assert data.batch_size == (2, 2, 3)
    idx = data[schema.SCENE_INDEX_KEY]
    assert set(idx[0].flatten().tolist()) <= {0, 2, 4} and set(idx[1].flatten().tolist()) <= {1, 3}
    groups = data[schema.GROUP_ID_KEY]
    assert not set(groups[0].flatten().tolist()) & set(groups[1].flatten().tolist())
    expected = -(idx.float() * 0.5 * 4.5)  # constant velocity vs the expert of the tiny scenes
    torch.testing.assert_close(data["next", "reward"].squeeze(-1), expected)
    assert list(data[schema.LANGUAGE_KEY][0][0])  # non-tensor text crosses the process boundary


def test_collector_yields_scored_one_step_episodes():
    collector = Collector(env_factory(seed=0), ExpertPolicy(tiny_scenes(5)), frames_per_batch=4,
                          total_frames=8, auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    for batch in batches:
        assert batch.batch_size == (2, 2)
        assert batch["next", "done"].all()
        assert torch.equal(batch["next", "reward"], torch.zeros(2, 2, 1))  # the expert is exact
        assert batch["next", "reward_terms", "neg_l2"].shape == (2, 2)


@pytest.mark.slow  # spawns 2 processes; tests/training/test_workers.py runs the same through build_collector
def test_multisync_collector_two_workers():
    collector = MultiSyncCollector([env_factory(), env_factory()], ConstantVelocityPolicy(),
                                   frames_per_batch=8, total_frames=8,
                                   create_env_kwargs=[{"shard": (0, 2), "seed": 1},
                                                      {"shard": (1, 2), "seed": 2}],
                                   auto_register_policy_transforms=False)
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    assert batch.batch_size[:-1] == (2, 2)
    idx = batch[schema.SCENE_INDEX_KEY]
    assert set(idx[0].flatten().tolist()) <= {0, 2, 4} and set(idx[1].flatten().tolist()) <= {1, 3}
    torch.testing.assert_close(batch["next", "reward"].squeeze(-1), -(idx.float() * 0.5 * 4.5))

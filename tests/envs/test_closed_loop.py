"""ClosedLoopEnv: TorchRL's env contract, collectors and batched envs, groups, bad actions."""

import functools

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from explorevla_rl import schema
from explorevla_rl.envs.baseline_policies import ConstantVelocityPolicy
from explorevla_rl.envs.closed_loop import EPISODE_SCORE_KEY, ClosedLoopEnv
from explorevla_rl.sim.builder import build_scenario

HW = (8, 14)


@functools.cache
def _scenarios():
    return tuple(
        build_scenario(seed=s, road_type=t, duration_s=1.0) for s, t in ((21, "straight"), (22, "merge"))
    )


def _env(**kwargs):
    return ClosedLoopEnv(list(_scenarios()), image_hw=HW, **kwargs)


def test_env_passes_torchrl_spec_checks_and_groups_rows():
    env = _env(num_scenes=2, group_size=3, seed=0)
    check_env_specs(env)
    td = env.reset()
    assert td[schema.IMAGE_KEY].shape == (6, 2, 3, *HW)
    groups = td[schema.GROUP_ID_KEY].tolist()
    assert groups[:3] == [groups[0]] * 3 and groups[3:] == [groups[3]] * 3 and groups[0] != groups[3]
    assert td[schema.SCENE_INDEX_KEY].reshape(2, 3).unique(dim=1).shape == (2, 1)
    assert torch.equal(td[schema.IMAGE_KEY], env.world.images)


def test_episode_runs_to_its_end_and_reports_its_score():
    env = _env(num_scenes=1, group_size=2, seed=1)
    data = env.rollout(env.max_steps, ConstantVelocityPolicy(), break_when_any_done=False)
    assert data.batch_size == (2, env.max_steps)
    assert data["next", "done"][:, -1].all() and not data["next", "done"][:, 0].any()
    assert data["next", "truncated"][:, -1].any() or data["next", "terminated"][:, -1].any()
    cls = data[EPISODE_SCORE_KEY]
    torch.testing.assert_close(cls[:, -1], env.world.scores()["cls"].float())
    assert (cls[:, :-1] == 0).all()
    assert data["next", "reward_terms", "progress"].sum(-1).min() > 0


def test_collector_restarts_ended_rows_and_keeps_going():
    env = _env(num_scenes=2, group_size=1, seed=2)
    frames = 2 * (env.max_steps + 1)
    collector = Collector(
        env,
        ConstantVelocityPolicy(),
        frames_per_batch=frames,
        total_frames=frames,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == (2, env.max_steps + 1)
    assert batch["next", "done"][:, env.max_steps - 1].all()  # ended at the time limit, then restarted
    torch.testing.assert_close(batch[schema.STATE_KEY][:, 0], batch[schema.STATE_KEY][:, env.max_steps])
    assert torch.equal(batch[schema.IMAGE_KEY][:, 0], batch[schema.IMAGE_KEY][:, env.max_steps])


def test_parallel_env_runs_two_workers():
    env = ParallelEnv(
        2,
        functools.partial(_env, num_scenes=1),
        create_env_kwargs=[{"shard": (0, 2)}, {"shard": (1, 2)}],
        mp_start_method="fork",
    )
    try:
        env.set_seed(0)
        data = env.rollout(2, ConstantVelocityPolicy(), break_when_any_done=False)
    finally:
        env.close()
    assert data.batch_size == (2, 1, 2)
    assert data[schema.SCENE_INDEX_KEY][:, 0, 0].tolist() == [0, 1]


def test_bad_actions_end_episodes_but_a_missing_action_is_an_error():
    env = _env(num_scenes=1, group_size=2, seed=0)
    td = env.reset()
    action = torch.zeros(2, 8, 3)
    action[0] = float("inf")
    td[schema.ACTION_KEY] = action
    out = env.step(td)
    assert out["next", "reward_terms", "invalid"].tolist() == [True, False]
    assert out["next", "reward"][0].item() == 0.0 and out["next", "terminated"].squeeze(-1).tolist() == [
        True,
        False,
    ]
    with pytest.raises(KeyError, match="no 'action' entry"):
        env.step(env.reset().exclude(schema.ACTION_KEY))

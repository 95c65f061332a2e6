import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from explorevla_rl.distributed.step_draws import SharedNoisePolicy, StepShardSampler
from explorevla_rl.envs.sampling import RandomSampler
from explorevla_rl.policies import make_trajectory_actor


def test_one_rank_draws_what_the_random_sampler_draws():
    ours, theirs = StepShardSampler(10, batch_size=4, rank=0, world_size=1, seed=3), RandomSampler(
        10, batch_size=4, seed=3)
    for _ in range(4):  # across an epoch boundary too
        assert torch.equal(ours.sample()[0], theirs.sample()[0])


@pytest.mark.parametrize("world_size", [2, 4])
def test_ranks_split_the_one_process_draw(world_size):
    whole = RandomSampler(9, batch_size=8, seed=1)
    ranks = [StepShardSampler(9, batch_size=8 // world_size, rank=r, world_size=world_size, seed=1)
             for r in range(world_size)]
    for _ in range(3):
        expected = whole.sample()[0]
        got = torch.cat([s.sample()[0] for s in ranks])
        assert torch.equal(got, expected)
    for s in ranks:  # a reseed restarts every rank's draw alike
        s.set_seed(1)
    whole.set_seed(1)
    assert torch.equal(torch.cat([s.sample()[0] for s in ranks]), whole.sample()[0])
    assert [s.shard.index for s in ranks] == list(range(world_size))


class Planner(nn.Module):
    def __init__(self):
        super().__init__()
        self.head = nn.Linear(8, 48)

    def plan(self, image, state, command):
        loc, log_std = self.head(state).view(-1, 8, 3, 2).unbind(-1)
        return loc, log_std.clamp(-3, 1)


def _obs(n):
    return TensorDict({("observation", "image"): torch.zeros(n, 2, 3, 8, 8, dtype=torch.uint8),
                       ("observation", "state"): torch.randn(n, 8),
                       ("observation", "command"): torch.ones(n, dtype=torch.int64)}, batch_size=[n])


def test_ranks_sample_the_rows_of_the_whole_batch():
    actor = make_trajectory_actor(Planner())
    obs = _obs(8)
    whole = SharedNoisePolicy(actor)
    whole.set_seed(11)
    with set_exploration_type(ExplorationType.RANDOM):
        expected = whole(obs.clone())
        parts = []
        for rank in range(2):
            policy = SharedNoisePolicy(actor, rank=rank, world_size=2)
            policy.set_seed(11)
            parts.append(policy(obs[4 * rank:4 * (rank + 1)].clone()))
    got = torch.cat(parts)
    torch.testing.assert_close(got["action"], expected["action"])
    torch.testing.assert_close(got["action_log_prob"], expected["action_log_prob"])
    # the log-prob is the actor's own density of the sampled action
    dist = actor.get_dist(obs.clone())
    torch.testing.assert_close(expected["action_log_prob"], dist.log_prob(expected["action"]))
    # another seed, other noise; the global RNG is never touched
    state = torch.get_rng_state()
    whole.set_seed(12)
    with set_exploration_type(ExplorationType.RANDOM):
        other = whole(obs.clone())["action"]
    assert not torch.allclose(other, expected["action"])
    assert torch.equal(state, torch.get_rng_state())


def test_deterministic_mode_returns_the_mean():
    actor = make_trajectory_actor(Planner())
    obs = _obs(3)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = SharedNoisePolicy(actor)(obs.clone())
    torch.testing.assert_close(out["action"], out["loc"])


def test_only_trajectory_actors_are_accepted():
    with pytest.raises(TypeError, match="needs the ProbabilisticActor of make_trajectory_actor"):
        SharedNoisePolicy(nn.Linear(2, 2))
    with pytest.raises(ValueError, match="rank must be in"):
        SharedNoisePolicy(make_trajectory_actor(Planner()), rank=2, world_size=2)

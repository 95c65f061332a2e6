"""The trajectory actor: keys, log-prob, deterministic mean, batch shapes, a TorchRL Collector."""

import pytest
import torch
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from explorevla_rl import schema
from explorevla_rl.policies import make_trajectory_actor

from ._tiny import FRAMES, IMAGE_HW, TinyPlanner, tiny_observation


def test_actor_writes_action_and_log_prob():
    actor = make_trajectory_actor(TinyPlanner())
    td = actor(tiny_observation(5))
    assert td[schema.ACTION_KEY].shape == (5, 8, 3) and td[schema.ACTION_LOG_PROB_KEY].shape == (5,)
    normal = torch.distributions.Normal(td["loc"], td["scale"])
    expected = normal.log_prob(td[schema.ACTION_KEY]).sum(dim=(-1, -2))
    assert torch.allclose(td[schema.ACTION_LOG_PROB_KEY], expected, atol=1e-5)
    assert not torch.equal(td[schema.ACTION_KEY], td["loc"])  # default: sampling


def test_deterministic_returns_mean():
    model = TinyPlanner()
    obs = tiny_observation(4)
    det = make_trajectory_actor(model, deterministic=True)(obs.clone())
    loc, log_std = model.plan(obs[schema.IMAGE_KEY], obs[schema.STATE_KEY], obs[schema.COMMAND_KEY])
    assert torch.equal(det[schema.ACTION_KEY], loc)
    assert torch.allclose(det["scale"], log_std.exp())
    sampler = make_trajectory_actor(model)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(sampler(obs.clone())[schema.ACTION_KEY], loc)
    with set_exploration_type(ExplorationType.RANDOM):
        assert not torch.equal(make_trajectory_actor(model, deterministic=True)(obs.clone())["action"], loc)


def test_get_dist_does_not_resample():
    actor = make_trajectory_actor(TinyPlanner())
    td = actor(tiny_observation(3))
    dist = actor.get_dist(td.clone())
    assert dist.event_shape == (8, 3)
    assert torch.equal(dist.log_prob(td["action"]), td["action_log_prob"])


def test_leading_batch_shape():
    actor = make_trajectory_actor(TinyPlanner(), deterministic=True)
    flat = actor(tiny_observation(6))
    nested = actor(tiny_observation(6).reshape(3, 2))
    assert nested["action"].shape == (3, 2, 8, 3) and nested["action_log_prob"].shape == (3, 2)
    assert torch.allclose(nested["action"].reshape(6, 8, 3), flat["action"], atol=1e-6)


def test_log_std_bounds_clamp():
    actor = make_trajectory_actor(TinyPlanner(), log_std_bounds=(-0.5, -0.4))
    scale = actor(tiny_observation(2))["scale"]
    low, high = torch.tensor([-0.5, -0.4]).exp()
    assert (scale >= low - 1e-7).all() and (scale <= high + 1e-7).all()
    with pytest.raises(ValueError, match="log_std_bounds"):
        make_trajectory_actor(TinyPlanner(), log_std_bounds=(1.0, 0.0))


def test_bad_models_raise():
    with pytest.raises(TypeError, match="no plan"):
        make_trajectory_actor(nn.Linear(2, 2))

    class Wrong(nn.Module):
        def plan(self, image, state, command):
            return torch.zeros(state.shape[0], 7, 3), torch.zeros(state.shape[0], 7, 3)

    with pytest.raises(ValueError, match="'plan loc' has shape"):
        make_trajectory_actor(Wrong())(tiny_observation(2))


class _OneStepEnv(EnvBase):
    """A one-step env with the schema's observation keys; reward = -mean |action|."""

    def __init__(self, n: int):
        super().__init__(batch_size=(n,))
        self.obs = tiny_observation(n)
        self.observation_spec = Composite(
            observation=Composite(
                image=Unbounded(shape=(n, FRAMES, 3, *IMAGE_HW), dtype=torch.uint8),
                state=Unbounded(shape=(n, schema.STATE_DIM)),
                command=Unbounded(shape=(n,), dtype=torch.int64), shape=(n,)),
            shape=(n,))
        self.action_spec = Unbounded(shape=(n, schema.NUM_POSES, 3))
        self.reward_spec = Unbounded(shape=(n, 1))

    def _reset(self, td, **kwargs):
        return self.obs.clone()

    def _step(self, td):
        done = torch.ones(*self.batch_size, 1, dtype=torch.bool)
        out = self.obs.clone()
        out.update({"reward": -td["action"].abs().mean(dim=(-1, -2)).unsqueeze(-1), "done": done,
                    "terminated": done.clone()})
        return out

    def _set_seed(self, seed):
        return seed


def test_actor_in_torchrl_collector():
    env = _OneStepEnv(4)
    actor = make_trajectory_actor(TinyPlanner())
    collector = Collector(env, actor, frames_per_batch=8, total_frames=8,
                          auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    flat = batch.reshape(-1)
    assert flat["action"].shape == (8, 8, 3) and flat["action_log_prob"].shape == (8,)
    assert flat[("next", "reward")].shape == (8, 1)
    # the stored log-prob is the actor's density of the stored action
    log_prob = actor.get_dist(flat.clone()).log_prob(flat["action"])
    assert torch.allclose(log_prob, flat["action_log_prob"], atol=1e-5)


class _CountingPlanner(TinyPlanner):
    """TinyPlanner that records how many rows each ``plan`` call received."""

    def __init__(self):
        super().__init__()
        self.rows_seen: list[int] = []

    def plan(self, image, state, command):
        self.rows_seen.append(state.shape[0])
        return super().plan(image, state, command)


def test_identical_consecutive_rows_share_one_plan_call_with_the_same_values_and_gradients():
    torch.manual_seed(0)
    scenes = tiny_observation(3, seed=1)
    rows = scenes[torch.tensor([0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 0, 0])]  # 4 runs; the last repeats 0
    shared_model, plain_model = _CountingPlanner(), _CountingPlanner()
    plain_model.load_state_dict(shared_model.state_dict())
    shared = make_trajectory_actor(shared_model)
    plain = make_trajectory_actor(plain_model, share_identical_rows=False)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = shared(rows.clone()), plain(rows.clone())
    assert shared_model.rows_seen == [4] and plain_model.rows_seen == [14]
    torch.testing.assert_close(a["loc"], b["loc"], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(a["scale"], b["scale"], rtol=1e-6, atol=1e-6)
    # the log-prob gradient through a shared plan equals the per-row one
    action = torch.randn(14, schema.NUM_POSES, 3)
    for actor, model in ((shared, shared_model), (plain, plain_model)):
        model.zero_grad()
        td = rows.clone()
        td["action"] = action
        actor.get_dist(td).log_prob(action).sum().backward()
    for (name, p), q in zip(shared_model.named_parameters(), plain_model.parameters()):
        scale = float(q.grad.abs().max()) + 1.0  # float32 sums in another order: relative agreement
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-5, atol=1e-5 * scale, msg=name)
    # rows that differ only in the command are not merged
    other = rows[:2].clone()
    other[schema.COMMAND_KEY] = torch.tensor([0, 1])
    shared_model.rows_seen.clear()
    shared(other)
    assert shared_model.rows_seen == [2]

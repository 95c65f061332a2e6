"""`SceneReplayEnv`: a one-step TorchRL env over logged scenes; the action is a whole trajectory.

Each reset draws ``num_scenes`` scenes and repeats each ``group_size`` times (the G candidates of
GRPO): rows ``[k * G, (k + 1) * G)`` show scene k and share a ``group_id``. The step scores every
row's trajectory with the reward module (PDMS v1 by default) and ends the episode (``done`` and
``terminated`` True).

Example:
    >>> import torch
    >>> from torchrl.envs.utils import check_env_specs
    >>> from explorevla_rl import schema
    >>> from explorevla_rl.envs import SceneReplayEnv
    >>> from explorevla_rl.rewards import RewardModule
    >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
    >>> scenes = stack_scenes([Scene.blank(token=f"s{i}", image_hw=(8, 8)) for i in range(3)])
    >>> forward = lambda td, scenes: td["action"][:, -1, 0]   # a toy term: distance covered
    >>> forward.name = "forward"
    >>> env = SceneReplayEnv(scenes, reward=RewardModule([forward]), num_scenes=2, group_size=2, seed=0)
    >>> td = env.reset()
    >>> td[schema.IMAGE_KEY].shape, td[schema.GROUP_ID_KEY].tolist()
    (torch.Size([4, 2, 3, 8, 8]), [0, 0, 1, 1])
    >>> td[schema.ACTION_KEY] = torch.ones(4, 8, 3)
    >>> out = env.step(td)
    >>> out["next", "reward"].squeeze(-1), out["next", "done"].all().item()
    (tensor([1., 1., 1., 1.]), True)
    >>> env.reward_key, out["next", "reward_terms", "forward"]
    ('reward', tensor([1., 1., 1., 1.]))
    >>> check_env_specs(env)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from explorevla_rl import schema
from explorevla_rl.envs.sampling import SceneSampler, Shard, make_sampler
from explorevla_rl.envs.source import SceneSource, as_scene_source
from explorevla_rl.rewards.module import RewardModule
from explorevla_rl.rewards.pdm import PDMReward
from explorevla_rl.rewards.plugins import load_reward_term
from explorevla_rl.scenes.privileged import agent_features
from explorevla_rl.scenes.scene import Scene


def scene_observation(scenes: Scene) -> TensorDict:
    """The observation entries of a scene batch ``[B]`` (image, state, command, language, and the
    privileged agent features that only a ``ModelConfig.privileged_agents`` model reads).

    Shapes:
        scenes [B] -> image uint8 [B, T+1, 3, H, W], state float32 [B, 8], command int64 [B], language [B]
        str, privileged_agents float32 [B, 5]
    """
    command = scenes.command.to(torch.int64)  # [B]
    state = schema.ego_state_features(scenes.ego_velocity_mps[..., -1, :],
                                      scenes.ego_acceleration_mps2[..., -1, :], command)  # [B, 8]
    texts = [t if t else schema.COMMAND_TEXT[schema.Command(c)]
             for t, c in zip(list(scenes.command_text), command.tolist())]
    out = TensorDict({schema.IMAGE_KEY: scenes.camera_image, schema.STATE_KEY: state,
                      schema.COMMAND_KEY: command,
                      schema.PRIVILEGED_AGENTS_KEY: agent_features(scenes)}, batch_size=scenes.batch_size)
    out.set(schema.LANGUAGE_KEY, texts)
    return out


class SceneReplayEnv(EnvBase):
    """One-step scene-replay env: observe a scene, act with a trajectory ``[8, 3]``, get its reward.

    Args:
        scenes: a `SceneDataset`, a `Scene` batch ``[B]``, or a dataset directory (opened as a
            `SceneDataset`; ``split`` picks a split).
        reward: a `RewardModule`, one reward term, or a list of terms (a str item is loaded with
            `load_reward_term`, e.g. ``"lane_centering"``); default ``RewardModule([PDMReward("v1")])``.
        num_scenes: scenes drawn per reset (B). group_size: rows per scene (G); batch ``[B * G]``.
        sampling: ``"random"`` (endless, reshuffled epochs) or ``"sequential"`` (one walk; see
            `exhausted` and `schema.PADDING_KEY`).
        seed: seeds the scene draw; equal seeds give equal rollouts.
        device: where observations and rewards live (scenes are moved there for scoring).
        shard: ``(rank, world_size)``, ``(rank, world_size, worker, num_workers)`` or a `Shard`: the
            slice of scenes this env draws from, so that parallel envs never share a scene.

    Shapes (keys of `explorevla_rl.schema`, N = B * G): observation ``IMAGE_KEY`` uint8 ``[N, T+1, 3, H, W]``,
    ``STATE_KEY`` float32 ``[N, 8]``, ``COMMAND_KEY`` int64 ``[N]``, ``LANGUAGE_KEY`` str ``[N]``,
    ``SCENE_INDEX_KEY`` / ``GROUP_ID_KEY`` int64 ``[N]``, `schema.PADDING_KEY` bool ``[N]``,
    ``EXPERT_ACTION_KEY`` float32 ``[N, 8, 3]`` and ``EXPERT_VALID_KEY`` bool ``[N]`` (the logged expert
    trajectory, for behaviour cloning; not an input of the policy); action
    ``"action"`` float32 ``[N, 8, 3]``; ``("next", "reward")`` float32 ``[N, 1]``;
    ``("next", "reward_terms", name)`` ``[N]`` per entry of the reward module. ``"reward"`` is the only
    reward key (``env.reward_key``); the terms are an observation (in ``observation_spec``; a reset
    writes them as zeros, as TorchRL's ``RewardSum`` does its ``episode_reward``). Group ids are unique
    over resets and shards. Every row ends after its one step, so every reset redraws the whole batch.

    Example:
        >>> from explorevla_rl.scenes.scene import Scene
        >>> zero = lambda td, scenes: td["action"][:, 0, 0] * 0
        >>> zero.name = "zero"
        >>> env = SceneReplayEnv(Scene.blank(image_hw=(4, 4)), reward=[zero], group_size=3)
        >>> env.batch_size, env.action_spec.shape
        (torch.Size([3]), torch.Size([3, 8, 3]))
    """

    def __init__(self, scenes: object, *, reward: RewardModule | object | Sequence[object] | None = None,
                 num_scenes: int = 1, group_size: int = 1, sampling: str = "random", seed: int | None = None,
                 device: torch.device | str | None = None, shard: Shard | tuple[int, ...] | None = None,
                 split: str | None = None) -> None:
        for name, value in (("num_scenes", num_scenes), ("group_size", group_size)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"SceneReplayEnv: {name} must be an int >= 1, got {value!r}")
        super().__init__(batch_size=[num_scenes * group_size], device=device)
        self.num_scenes = num_scenes
        self.group_size = group_size
        self.source: SceneSource = as_scene_source(scenes, split=split)
        self.reward_module = self._as_reward_module(reward)
        self.reward_module.bind_source(self.source)  # terms may prepare the scenes once (PDMReward does)
        self.sampling = sampling
        self.sampler: SceneSampler = make_sampler(sampling, len(self.source), batch_size=num_scenes,
                                                  shard=shard, seed=seed)
        self._num_resets = 0
        # (scene_index [N], scenes [N]) of the last reset
        self._last_reset: tuple[torch.Tensor, Scene] | None = None
        self._make_specs(self.source.batch([0]))
        if seed is not None:
            self.set_seed(seed)

    # ----------------------------------------------------------------------------------------------
    @staticmethod
    def _as_reward_module(reward: object) -> RewardModule:
        if reward is None:
            return RewardModule([PDMReward("v1")])
        if isinstance(reward, RewardModule):
            return reward
        terms = list(reward) if isinstance(reward, Sequence) and not isinstance(reward, str) else [reward]
        return RewardModule([load_reward_term(t) if isinstance(t, str) else t for t in terms])

    def _make_specs(self, probe: Scene) -> None:
        n = self.batch_size
        frames, channels, height, width = probe.camera_image.shape[1:]
        dev = self.device
        self.observation_spec = Composite(
            observation=Composite(
                image=Bounded(low=0, high=255, shape=(*n, frames, channels, height, width), dtype=torch.uint8,
                              device=dev),
                state=Unbounded(shape=(*n, schema.STATE_DIM), dtype=torch.float32, device=dev),
                command=Categorical(len(schema.Command), shape=n, dtype=torch.int64, device=dev),
                privileged_agents=Unbounded(shape=(*n, schema.PRIVILEGED_AGENTS_DIM), dtype=torch.float32,
                                            device=dev),
                shape=n, device=dev),
            **{schema.LANGUAGE_KEY: NonTensor(shape=n, batched=True, device=dev,
                                              example_data=schema.COMMAND_TEXT[schema.Command.STRAIGHT]),
               schema.SCENE_INDEX_KEY: Bounded(low=0, high=len(self.source) - 1, shape=n, dtype=torch.int64,
                                               device=dev),
               schema.GROUP_ID_KEY: Unbounded(shape=n, dtype=torch.int64, device=dev),
               "expert": Composite(action=Unbounded(shape=(*n, schema.NUM_POSES, 3), dtype=torch.float32,
                                                    device=dev),
                                   valid=Categorical(2, shape=n, dtype=torch.bool, device=dev), shape=n,
                                   device=dev),
               schema.PADDING_KEY: Categorical(2, shape=n, dtype=torch.bool, device=dev),
               schema.REWARD_TERMS_KEY[-1]: self.reward_module.terms_spec(n, device=dev)},
            shape=n, device=dev)
        self.action_spec = Unbounded(shape=(*n, schema.NUM_POSES, 3), dtype=torch.float32, device=dev)
        self.reward_spec = self.reward_module.reward_spec(n, device=dev)

    @property
    def exhausted(self) -> bool:
        """True when a sequential walk has drawn every scene of its shard (the next reset raises)."""
        return self.sampler.exhausted

    def restart_sampling(self) -> None:
        """Start a sequential walk again from its first scene."""
        restart = getattr(self.sampler, "restart", None)
        if restart is not None:
            restart()

    # ----------------------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: object) -> TensorDictBase:
        b, g = self.num_scenes, self.group_size
        index, padding = self.sampler.sample()  # [B], [B]
        scenes = self.source.batch(index.tolist())  # Scene [B]
        if self.device is not None:
            scenes = scenes.to(self.device)
        shard = self.sampler.shard
        # [B], unique over resets and shards
        group = (self._num_resets * b + torch.arange(b)) * shard.count + shard.index
        self._num_resets += 1
        obs = scene_observation(scenes)  # [B]
        out = obs.repeat_interleave(g, dim=0)  # [N], rows of a group adjacent
        out.set(schema.SCENE_INDEX_KEY, index.repeat_interleave(g).to(out.device))
        out.set(schema.GROUP_ID_KEY, group.repeat_interleave(g).to(out.device))
        out.set(schema.PADDING_KEY, padding.repeat_interleave(g).to(out.device))
        valid = scenes.has_expert.reshape(b)  # [B]
        expert = torch.where(valid[:, None, None], scenes.expert_poses, 0.0).to(torch.float32)  # [B, P, 3]
        out.set(schema.EXPERT_ACTION_KEY, expert.repeat_interleave(g, dim=0).to(out.device))
        out.set(schema.EXPERT_VALID_KEY, valid.repeat_interleave(g).to(out.device))
        # the reward terms are an observation: zeros until the step scores the rows
        out.set(schema.REWARD_TERMS_KEY[-1], self.observation_spec[schema.REWARD_TERMS_KEY[-1]].zero()
                .to(out.device))
        # repeat_interleave, not indexing: it copies the scenes' str lists in one go
        self._last_reset = (out.get(schema.SCENE_INDEX_KEY), scenes.repeat_interleave(g, dim=0))
        return out if self.device is None else out.to(self.device)

    def _scenes_of(self, scene_index: torch.Tensor) -> Scene:
        """The scenes ``[N]`` of the rows (from the last reset when it matches, else fetched)."""
        last = self._last_reset
        if last is not None and torch.equal(last[0], scene_index.to(last[0].device)):
            return last[1]
        unique, inverse = torch.unique(scene_index.cpu(), return_inverse=True)
        scenes = self.source.batch(unique.tolist())[inverse]  # [N]
        return scenes if self.device is None else scenes.to(self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.batch_size[0]
        action = tensordict.get(schema.ACTION_KEY, None)
        hint = (f"the action is a trajectory of {schema.NUM_POSES} poses (x, y, heading) in the current "
                f"rear-axle frame: a float32 tensor of shape [{n}, {schema.NUM_POSES}, 3]")
        if action is None:
            raise KeyError(f"SceneReplayEnv.step: no {schema.ACTION_KEY!r} entry; {hint}")
        schema.check_shape(action, (n, schema.NUM_POSES, 3), key=schema.ACTION_KEY, dtype=torch.float32,
                           hint=hint)
        scenes = self._scenes_of(tensordict.get(schema.SCENE_INDEX_KEY))
        rewards = self.reward_module(tensordict, scenes)  # reward [N, 1], reward_terms [N]
        obs_keys = [schema.IMAGE_KEY, schema.STATE_KEY, schema.COMMAND_KEY, schema.PRIVILEGED_AGENTS_KEY,
                    schema.LANGUAGE_KEY, schema.SCENE_INDEX_KEY, schema.GROUP_ID_KEY, schema.PADDING_KEY,
                    schema.EXPERT_ACTION_KEY, schema.EXPERT_VALID_KEY]
        out = tensordict.select(*obs_keys, strict=False)  # the expert entries ride along when present
        out.update(rewards.to(out.device))
        done = torch.ones(n, 1, dtype=torch.bool, device=out.device)
        out.set(schema.DONE_KEY, done)
        out.set(schema.TERMINATED_KEY, done.clone())
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.sampler.set_seed(seed)
        self._num_resets = 0


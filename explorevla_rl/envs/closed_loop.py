"""`ClosedLoopEnv`: the closed-loop world as a multi-step TorchRL env (beside the one-step `SceneReplayEnv`).

Same observation keys and action as `SceneReplayEnv`: each step the policy sees the camera (0.5 s ago
and now), the ego status and the command, and answers with a trajectory ``[8, 3]``; the world executes
its first 0.5 s (`explorevla_rl.sim.world.ClosedLoopWorld`), the agents move, the camera is re-rendered.
An episode ends with ``terminated`` on an at-fault collision, leaving the drivable area, completing the
route or an invalid action, and with ``truncated`` at the time limit (15 s by default).

Per step ``("next", "reward")`` is ``NC x DAC x (5 progress K + 5 TTC + 2 comfort) / 12 / K`` (K steps per
episode: a whole clean episode returns about 1) with the terms under ``("next", "reward_terms", ...)``;
the step that ends an episode also carries its closed-loop score (``reward_terms/episode_score``, 0
before). ``reset()`` draws new scenarios (B of them, each on G adjacent rows sharing a ``group_id``); a
reset with a ``"_reset"`` mask (TorchRL's auto-reset of ended rows under collectors) restarts those rows'
episodes.

Example:
    >>> import torch
    >>> from torchrl.envs.utils import check_env_specs
    >>> from explorevla_rl import schema
    >>> from explorevla_rl.envs.closed_loop import ClosedLoopEnv
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> scenarios = [build_scenario(seed=s, road_type="straight", duration_s=1.0) for s in (1, 2)]
    >>> env = ClosedLoopEnv(scenarios, num_scenes=1, group_size=2, image_hw=(8, 14), seed=0)
    >>> td = env.reset()
    >>> td[schema.IMAGE_KEY].shape, td[schema.GROUP_ID_KEY].tolist()
    (torch.Size([2, 2, 3, 8, 14]), [0, 0])
    >>> td[schema.ACTION_KEY] = torch.zeros(2, 8, 3)  # stop
    >>> out = env.step(td)
    >>> out["next", "reward"].shape, out["next", "done"].any().item()
    (torch.Size([2, 1]), False)
    >>> check_env_specs(env)
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from explorevla_rl import schema
from explorevla_rl.envs.sampling import SceneSampler, Shard, make_sampler
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.sim.scenario import Scenario
from explorevla_rl.sim.source import ScenarioSet
from explorevla_rl.sim.world import STEP_TERMS, ClosedLoopWorld

__all__ = ["EPISODE_SCORE_KEY", "ClosedLoopEnv"]

#: the closed-loop score (CLS) of an episode, set on the step that ends it (0 before)
EPISODE_SCORE_KEY = ("next", "reward_terms", "episode_score")


def _image_hw_of(source: ScenarioSet) -> tuple[int, int]:
    if source.path is not None:

        return tuple(SceneDataset(source.path, split=source.split)[0].camera_image.shape[-2:])
    return (64, 112)


class ClosedLoopEnv(EnvBase):
    """A multi-step closed-loop driving env over synthetic scenarios (see the module docstring).

    Args:
        scenarios: a `sim.source.ScenarioSet`, a synthetic dataset directory (``split`` picks the split) or
            a sequence of `Scenario` s.
        num_scenes: scenarios per full reset (B); group_size: rows per scenario (G); batch ``[B * G]``.
        reactive: reactive IDM agents instead of the replayed log.
        replan_interval_s: time executed per step.
        duration_s: episode length (for a dataset path; given scenarios carry theirs).
        image_hw: camera size (default: the dataset's, else 64 x 112).
        sampling: ``"random"`` or ``"sequential"`` (as `SceneReplayEnv`; see `exhausted`).
        seed: seeds the scenario draw.
        device: where the world and the observations live.
        shard: the slice of scenarios this env draws from (as `SceneReplayEnv`).

    Shapes: the keys of `SceneReplayEnv` (N = B * G): observation ``IMAGE_KEY`` uint8 ``[N, 2, 3, H, W]``,
    ``STATE_KEY`` float32 ``[N, 8]``, ``COMMAND_KEY`` int64 ``[N]``, ``LANGUAGE_KEY`` str ``[N]``,
    ``SCENE_INDEX_KEY`` / ``GROUP_ID_KEY`` int64 ``[N]``, ``PADDING_KEY`` bool ``[N]``; ``"action"`` float32
    ``[N, 8, 3]``; ``("next", "reward")`` ``[N, 1]``; ``("next", "reward_terms", name)`` float32 ``[N]`` for
    ``nc, dac, ttc, comfort, progress, episode_score`` and bool ``invalid``; ``done``, ``terminated``,
    ``truncated`` bool ``[N, 1]``. ``env.world`` is the `ClosedLoopWorld` of the last full reset (its
    ``scores()`` give
    every episode score; ``None`` before the first reset).

    Example:
        >>> from explorevla_rl.sim.builder import build_scenario
        >>> env = ClosedLoopEnv([build_scenario(seed=3, road_type="merge", duration_s=1.0)], image_hw=(4, 6))
        >>> env.batch_size, env.max_steps
        (torch.Size([1]), 2)
    """

    def __init__(
        self,
        scenarios: ScenarioSet | str | os.PathLike | Sequence[Scenario],
        *,
        num_scenes: int = 1,
        group_size: int = 1,
        reactive: bool = False,
        replan_interval_s: float = 0.5,
        duration_s: float | None = None,
        image_hw: tuple[int, int] | None = None,
        sampling: str = "random",
        seed: int | None = None,
        device: torch.device | str | None = None,
        shard: Shard | tuple[int, ...] | None = None,
        split: str | None = None,
    ) -> None:
        for name, value in (("num_scenes", num_scenes), ("group_size", group_size)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"ClosedLoopEnv: {name} must be an int >= 1, got {value!r}")
        super().__init__(batch_size=[num_scenes * group_size], device=device)
        self.source = (
            scenarios
            if isinstance(scenarios, ScenarioSet)
            else ScenarioSet(scenarios, split=split, duration_s=duration_s)
        )
        self.num_scenes, self.group_size = num_scenes, group_size
        self.reactive = bool(reactive)
        self.replan_interval_s = float(replan_interval_s)
        self.image_hw = tuple(image_hw) if image_hw is not None else _image_hw_of(self.source)
        self.sampling = sampling
        self.sampler: SceneSampler = make_sampler(
            sampling, len(self.source), batch_size=num_scenes, shard=shard, seed=seed
        )
        self._num_resets = 0
        self.world: ClosedLoopWorld | None = None
        self._rows: dict[str, torch.Tensor] = {}
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # ----------------------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        n, dev = self.batch_size, self.device
        H, W = self.image_hw
        frames = schema.NUM_EGO_HISTORY - 2  # 0.5 s ago and now, as the logged scenes
        self.observation_spec = Composite(
            observation=Composite(
                image=Bounded(low=0, high=255, shape=(*n, frames, 3, H, W), dtype=torch.uint8, device=dev),
                state=Unbounded(shape=(*n, schema.STATE_DIM), dtype=torch.float32, device=dev),
                command=Categorical(len(schema.Command), shape=n, dtype=torch.int64, device=dev),
                shape=n,
                device=dev,
            ),
            **{
                schema.LANGUAGE_KEY: NonTensor(
                    shape=n,
                    batched=True,
                    device=dev,
                    example_data=schema.COMMAND_TEXT[schema.Command.STRAIGHT],
                ),
                schema.SCENE_INDEX_KEY: Bounded(
                    low=0, high=len(self.source) - 1, shape=n, dtype=torch.int64, device=dev
                ),
                schema.GROUP_ID_KEY: Unbounded(shape=n, dtype=torch.int64, device=dev),
                schema.PADDING_KEY: Categorical(2, shape=n, dtype=torch.bool, device=dev),
            },
            shape=n,
            device=dev,
        )
        self.action_spec = Unbounded(shape=(*n, schema.NUM_POSES, 3), dtype=torch.float32, device=dev)
        terms = {
            k: Unbounded(shape=n, dtype=torch.float32, device=dev) for k in (*STEP_TERMS, "episode_score")
        }
        terms["invalid"] = Categorical(2, shape=n, dtype=torch.bool, device=dev)
        self.reward_spec = Composite(
            reward=Unbounded(shape=(*n, 1), dtype=torch.float32, device=dev),
            reward_terms=Composite(terms, shape=n, device=dev),
            shape=n,
            device=dev,
        )
        flag = Categorical(2, shape=(*n, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=n, device=dev
        )

    @property
    def group_ids(self) -> torch.Tensor:
        """The group id of every row of the current world ``[N]``."""
        return self._rows[schema.GROUP_ID_KEY].to(self.device)

    @property
    def max_steps(self) -> int:
        """Steps of a whole episode (the time limit)."""
        return max(1, int(self.source.duration_s / self.replan_interval_s + 1e-9))

    @property
    def exhausted(self) -> bool:
        """True when a sequential walk has drawn every scenario of its shard (the next full reset raises)."""
        return self.sampler.exhausted

    def _new_world(self) -> None:
        """Draw B scenarios and build the world of G rows each."""
        b, g = self.num_scenes, self.group_size
        index, padding = self.sampler.sample()  # [B], [B]
        shard = self.sampler.shard
        group = (
            self._num_resets * b + torch.arange(b)
        ) * shard.count + shard.index  # unique over resets/shards
        self._num_resets += 1
        scenarios = self.source.batch(index.tolist())
        rows = torch.arange(b).repeat_interleave(g)
        self.world = ClosedLoopWorld(
            scenarios,
            rows=rows,
            reactive=self.reactive,
            replan_interval_s=self.replan_interval_s,
            image_hw=self.image_hw,
            device=self.device,
        )
        self._rows = {
            schema.SCENE_INDEX_KEY: index.repeat_interleave(g),
            schema.GROUP_ID_KEY: group.repeat_interleave(g),
            schema.PADDING_KEY: padding.repeat_interleave(g),
        }

    def _observation(self) -> TensorDict:
        o = self.world.observation()
        command = o["command"]
        state = schema.ego_state_features(o["velocity_mps"], o["acceleration_mps2"], command)
        out = TensorDict(
            {schema.IMAGE_KEY: o["image"], schema.STATE_KEY: state, schema.COMMAND_KEY: command},
            batch_size=self.batch_size,
            device=self.device,
        )
        out.set(schema.LANGUAGE_KEY, [schema.COMMAND_TEXT[schema.Command(c)] for c in command.tolist()])
        for key, value in self._rows.items():
            out.set(key, value.to(self.device))
        return out

    # ----------------------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: object) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None or self.world is None:
            self._new_world()
        else:
            self.world.reset(mask.reshape(-1))
        return self._observation()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(schema.ACTION_KEY, None)
        if action is None:
            raise KeyError(
                f"ClosedLoopEnv.step: no {schema.ACTION_KEY!r} entry; the action is a trajectory of "
                f"{schema.NUM_POSES} poses (x, y, heading) in the current rear-axle frame, float32 "
                f"[{self.batch_size[0]}, {schema.NUM_POSES}, 3]"
            )
        out = self.world.step(action)
        ended_now = out["done"] & out["stepped"]
        cls = torch.where(ended_now, self.world.scores()["cls"], torch.zeros_like(out["reward"]))
        terms = {k: out[k].float() for k in STEP_TERMS}
        terms["episode_score"] = cls.float()
        terms["invalid"] = out["invalid"]
        result = self._observation()
        result.set(schema.REWARD_KEY[1:][0], out["reward"].float()[:, None])
        result.set("reward_terms", TensorDict(terms, batch_size=self.batch_size, device=self.device))
        for key in (schema.DONE_KEY, schema.TERMINATED_KEY, "truncated"):
            result.set(key, out[key][:, None].clone())
        return result

    def _set_seed(self, seed: int | None) -> None:
        self.sampler.set_seed(seed)
        self._num_resets = 0

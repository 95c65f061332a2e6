"""Closed-loop evaluation: drive a policy through every scenario of a split in `ClosedLoopEnv` and score it.

A policy is ``"expert"`` (the world's privileged planner, `sim.expert`), ``"constant_velocity"``,
``"stop"``, a checkpoint (a stage-1 directory or a GRPO ``last.pt``; its mean trajectory, TorchRL's
DETERMINISTIC exploration type) or any TensorDict module writing ``"action"``. Scenarios run
``batch_size`` at a time, each to its end; the summary averages the episode scores of
`sim.world.ClosedLoopWorld.scores` over the scenarios (definitions in ``docs/closed_loop.md``) and counts
the throughput in scene-steps per second (replanning steps of all scenarios, policy and rendering
included, over wall-clock time).

Example:
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> from explorevla_rl.eval.closed_loop import evaluate_closed_loop
    >>> scenarios = [build_scenario(seed=s, road_type="straight", duration_s=1.0) for s in (1, 2)]
    >>> out = evaluate_closed_loop("expert", scenarios, image_hw=(8, 14))
    >>> out["num_scenes"], out["cls"] > 0.9, sorted(out["per_scene"][0])[:3]
    (2, True, ['cls', 'collision', 'comfort'])
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from explorevla_rl import schema
from explorevla_rl.envs.baseline_policies import ConstantVelocityPolicy
from explorevla_rl.envs.closed_loop import ClosedLoopEnv
from explorevla_rl.eval.evaluate import as_policy
from explorevla_rl.sim.expert import expert_actions
from explorevla_rl.sim.scenario import Scenario
from explorevla_rl.sim.source import ScenarioSet
from explorevla_rl.sim.world import SCORE_KEYS, EndReason

__all__ = ["BUILT_IN_POLICIES", "SUMMARY_KEYS", "ClosedLoopExpert", "StopPolicy", "closed_loop_policy",
           "evaluate_closed_loop"]

BUILT_IN_POLICIES = ("expert", "constant_velocity", "stop")
#: the means a closed-loop evaluation reports (`evaluate_closed_loop`), beside ``per_scene``; the
#: collision and off-road flags' means under their rate names
SUMMARY_KEYS = (*(k for k in SCORE_KEYS if k not in ("collision", "offroad")), "collision_rate",
                "offroad_rate", "progress_m", "steps", "scene_steps_per_s", "seconds", "num_scenes")


class StopPolicy(TensorDictModuleBase):
    """Stand still: every pose at the origin (the tracker brakes to a stop and stays there).

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({schema.STATE_KEY: torch.zeros(2, 8)}, batch_size=[2])
        >>> float(StopPolicy()(td)["action"].abs().sum())
        0.0
    """

    def __init__(self) -> None:
        super().__init__()
        self.in_keys = [schema.STATE_KEY]
        self.out_keys = [schema.ACTION_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(schema.STATE_KEY)
        tensordict.set(schema.ACTION_KEY, state.new_zeros(*state.shape[:-1], schema.NUM_POSES, 3))
        return tensordict


class ClosedLoopExpert(TensorDictModuleBase):
    """The world's own planner as a policy of a `ClosedLoopEnv` (it reads the env's world: privileged).

    Example:
        >>> from explorevla_rl.sim.builder import build_scenario
        >>> env = ClosedLoopEnv([build_scenario(seed=1, road_type="curve", duration_s=1.0)], image_hw=(4, 6))
        >>> ClosedLoopExpert(env)(env.reset())["action"].shape
        torch.Size([1, 8, 3])
    """

    def __init__(self, env: ClosedLoopEnv) -> None:
        super().__init__()
        self.env = env
        self.in_keys = [schema.SCENE_INDEX_KEY]
        self.out_keys = [schema.ACTION_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(schema.ACTION_KEY, expert_actions(self.env.world).to(tensordict.device))
        return tensordict


def closed_loop_policy(
    policy: Any, env: ClosedLoopEnv, *, device: torch.device | str = "cpu"
) -> Callable[[TensorDictBase], TensorDictBase]:
    """A ``td -> td`` policy for ``env``: a built-in name, a model with ``plan``, or a TensorDict module /
    callable as it is."""

    if isinstance(policy, str) and policy == "expert":
        return ClosedLoopExpert(env)
    if isinstance(policy, str) and policy == "constant_velocity":

        return ConstantVelocityPolicy()
    if isinstance(policy, str) and policy == "stop":
        return StopPolicy()
    if isinstance(policy, str | Path):  # loading checkpoints is the training layer's (load_policy_model)
        error = TypeError if Path(policy).exists() else FileNotFoundError
        raise error(
            f"policy {str(policy)!r} is neither one of {BUILT_IN_POLICIES} nor a model: to drive a "
            "checkpoint (a stage-1 directory or a GRPO checkpoints/last.pt), pass "
            "explorevla_rl.training.builders.load_policy_model(path), as `explorevla-rl closed-loop` does"
        )
    return as_policy(policy)


def _summary(records: list[dict[str, Any]]) -> dict[str, float]:
    n = len(records)
    out = {k: sum(r[k] for r in records) / n for k in (*SCORE_KEYS, "progress_m", "steps")}
    out["collision_rate"], out["offroad_rate"] = out["collision"], out["offroad"]
    return out


@torch.no_grad()
def evaluate_closed_loop(
    policy: Any,
    scenarios: ScenarioSet | str | Sequence[Scenario],
    *,
    reactive: bool = False,
    split: str | None = "test",
    batch_size: int = 64,
    max_scenes: int | None = None,
    image_hw: tuple[int, int] | None = None,
    replan_interval_s: float = 0.5,
    device: torch.device | str | None = None,
    keep_world: int | None = None,
) -> dict[str, Any]:
    """Drive ``policy`` through the scenarios and score every episode.

    Args:
        policy: see `closed_loop_policy`.
        scenarios: a `ScenarioSet`, a synthetic dataset directory (``split`` picks the split) or scenarios.
        reactive: reactive agents instead of the replayed log.
        batch_size: scenarios driven together.
        max_scenes: only the first so many scenarios.
        keep_world: also return (under ``"world"``) the world of the batch holding this scenario index,
            done, for pictures (`sim.bev`), with ``"world_row"`` its row.

    Returns:
        ``{"num_scenes", "reactive", <every SCORE_KEYS mean>, "collision_rate", "offroad_rate",
        "scene_steps_per_s", "seconds", "per_scene": [{token, road_type, end_reason, scores...}]}``
    """
    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} must be >= 1")
    source = (
        scenarios
        if isinstance(scenarios, ScenarioSet)
        else ScenarioSet(
            scenarios, split=split if isinstance(scenarios, str | Path) else None, max_scenarios=max_scenes
        )
    )
    if max_scenes is not None and isinstance(scenarios, ScenarioSet):
        source = ScenarioSet(source.batch(range(min(len(source), max_scenes))))
    dev = torch.device(device) if device is not None else torch.device("cpu")
    batches = -(-len(source) // batch_size)
    per_batch = -(-len(source) // batches)  # even batches: the last one pads as little as it can
    env = ClosedLoopEnv(
        source,
        num_scenes=per_batch,
        reactive=reactive,
        sampling="sequential",
        image_hw=image_hw,
        replan_interval_s=replan_interval_s,
        device=dev,
        seed=0,
    )
    act = closed_loop_policy(policy, env, device=dev)
    records: list[dict[str, Any]] = []
    kept: dict[str, Any] = {}
    steps_done, seconds = 0, 0.0
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        while not env.exhausted:
            start = time.perf_counter()
            td = env.reset()
            while not bool(env.world.done.all()):
                td = act(td)
                td = step_mdp(env.step(td), keep_other=True)
            seconds += time.perf_counter() - start
            world = env.world
            scores = {k: v.tolist() for k, v in world.scores().items()}
            padding = td.get(schema.PADDING_KEY).tolist()
            index = td.get(schema.SCENE_INDEX_KEY).tolist()
            for row in range(world.num_rows):
                if padding[row]:
                    continue
                sc = world.scenarios[int(world.row_scenario[row])]
                steps_done += int(world.steps[row])
                records.append(
                    {
                        "index": index[row],
                        "token": sc.token,
                        "road_type": sc.road_type,
                        "end_reason": EndReason(int(world.end_reason[row])).name.lower(),
                        **{k: float(v[row]) for k, v in scores.items()},
                    }
                )
                if keep_world is not None and index[row] == keep_world:
                    kept = {"world": world, "world_row": row}
    summary = _summary(records)
    return {
        "num_scenes": len(records),
        "reactive": bool(reactive),
        **summary,
        "scene_steps_per_s": steps_done / max(seconds, 1e-9),
        "seconds": seconds,
        "per_scene": records,
        **kept,
    }

"""Evaluate a driving policy on a scene split with the PDM scorer: the paper's tables as a dict.

`evaluate` plans one trajectory per scene (the policy's mean, TorchRL's DETERMINISTIC exploration
type), scores it with `explorevla_rl.scoring.PDMScorer` (v1 PDMS or v2 EPDMS) and averages every
sub-score over the scenes. With ``best_of_n=N`` it also samples N trajectories per scene and keeps
the one the scorer ranks highest (the paper's dagger rows, an oracle upper bound).

Example:
    >>> import torch
    >>> from explorevla_rl.eval.evaluate import as_policy
    >>> from tensordict import TensorDict
    >>> policy = as_policy(lambda td: td.set("action", torch.zeros(td.shape[0], 8, 3)))
    >>> policy(TensorDict(batch_size=[2]))["action"].shape
    torch.Size([2, 8, 3])
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from explorevla_rl import defaults, schema
from explorevla_rl.envs.scene_replay import scene_observation
from explorevla_rl.envs.source import as_scene_source
from explorevla_rl.eval.tables import select_best, summarize
from explorevla_rl.scoring.scorer import PDMScorer
from explorevla_rl.seeds import offset_seed


def as_policy(actor_or_policy: Any) -> Callable[[TensorDictBase], TensorDictBase]:
    """A callable ``td -> td`` writing ``"action"``: an actor, a model with ``plan`` or a function."""
    if callable(getattr(actor_or_policy, "plan", None)):
        from explorevla_rl.policies import make_trajectory_actor

        return make_trajectory_actor(actor_or_policy)
    if not callable(actor_or_policy):
        raise TypeError(f"evaluate needs a TorchRL actor, a model with plan(image, state, command) or a "
                        f"callable td -> td writing 'action'; got {type(actor_or_policy).__name__}")
    return actor_or_policy


def planned_batches(policy: Callable[[TensorDictBase], TensorDictBase], scenes: Any, *,
                    split: str | None = None, batch_size: int = 16,
                    max_scenes: int | None = None) -> Iterator[tuple[list[int], Any, torch.Tensor]]:
    """``(indices, scenes [b], plan [b, P, 3])`` for consecutive batches of ``scenes``, in eval mode.

    ``scenes`` is a `SceneDataset`, a `Scene` batch or a dataset path (``split`` picks a split);
    ``max_scenes`` stops after that many. The policy's training mode is restored at the end, also when
    the loop stops early or fails. The evaluation loops (`evaluate`, ``evaluate_planning``) are built on it.
    """

    if batch_size < 1:
        raise ValueError(f"batch_size={batch_size} must be >= 1")
    source = as_scene_source(scenes, split=split)
    total = len(source) if max_scenes is None else min(len(source), int(max_scenes))
    was_training = getattr(policy, "training", False)
    if hasattr(policy, "eval"):
        policy.eval()
    try:
        for start in range(0, total, batch_size):
            index = list(range(start, min(start + batch_size, total)))
            batch = source.batch(index)  # Scene [b]
            yield index, batch, plan_trajectories(policy, batch, scene_index=index)  # [b, P, 3]
    finally:
        if was_training and hasattr(policy, "train"):
            policy.train()


def _policy_device(policy: Any) -> torch.device | None:
    params = getattr(policy, "parameters", None)
    if params is None:
        return None
    first = next(iter(params()), None)
    return first.device if first is not None else None


@torch.no_grad()
def plan_trajectories(policy: Callable[[TensorDictBase], TensorDictBase], scenes: Any, *,
                      num_samples: int | None = None,
                      scene_index: Sequence[int] | torch.Tensor | None = None) -> torch.Tensor:
    """The policy's trajectories for a scene batch.

    ``num_samples=None``: the deterministic trajectory (the Gaussian's mean); else ``num_samples``
    sampled ones per scene. ``scene_index`` (the scenes' indices in their source) is written to the
    observation's ``"scene_index"``, as the env does, for policies that look scenes up by it
    (`explorevla_rl.envs.baseline_policies.ExpertPolicy`).

    Shapes:
        scenes Scene [B] -> [B, P, 3] (deterministic) or [B, num_samples, P, 3] float32, policy's device
    """

    obs = scene_observation(scenes)  # [B]
    b = obs.shape[0]
    if scene_index is not None:
        index = torch.as_tensor(scene_index, dtype=torch.int64).reshape(-1)  # [B]
        if index.shape[0] != b:
            raise ValueError(f"scene_index has {index.shape[0]} entries for a batch of {b} scenes; pass one "
                             "index per scene")
        obs.set(schema.SCENE_INDEX_KEY, index)
    if num_samples is not None:
        obs = obs[torch.arange(b).repeat_interleave(num_samples)]  # [B * n]
    device = _policy_device(policy)
    if device is not None:
        obs = obs.to(device)
    mode = ExplorationType.DETERMINISTIC if num_samples is None else ExplorationType.RANDOM
    with set_exploration_type(mode):
        out = policy(obs)
    action = out.get(schema.ACTION_KEY)
    schema.check_shape(action, (obs.shape[0], schema.NUM_POSES, 3), key=schema.ACTION_KEY,
                       hint="the policy must write one trajectory [8, 3] per row")
    if num_samples is not None:
        action = action.reshape(b, num_samples, schema.NUM_POSES, 3)  # [B, n, P, 3]
    return action


def sampling_seed(seed: int, first_scene: int) -> int:
    """The seed of the best-of-N draw for the batch that starts at scene ``first_scene``.

    Example:
        >>> sampling_seed(0, 0) != sampling_seed(0, 16) != sampling_seed(1, 0)
        True
    """
    return offset_seed(seed, first_scene)


def _sampled(policy: Callable[[TensorDictBase], TensorDictBase], scenes: Any, *, num_samples: int,
             scene_index: Sequence[int], seed: int) -> torch.Tensor:
    """`plan_trajectories` with ``num_samples`` drawn from the global RNG seeded with ``seed``, then restored.

    Shapes: scenes Scene [b] -> [b, num_samples, P, 3]
    """
    device = _policy_device(policy)
    cuda = [device.index or 0] if device is not None and device.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):
        torch.manual_seed(seed)
        return plan_trajectories(policy, scenes, num_samples=num_samples, scene_index=scene_index)


def evaluate(actor_or_policy: Any, scenes: Any, *, version: str = "v1", best_of_n: int | None = None,
             split: str | None = None, batch_size: int = 16, max_scenes: int | None = None,
             seed: int = 0, return_trajectories: bool = False) -> dict[str, Any]:
    """Score a policy on every scene of ``scenes`` (a `SceneDataset`, a `Scene` batch or a dataset path).

    Args:
        version: ``"v1"`` (PDMS: NC, DAC, TTC, comfort, EP) or ``"v2"`` (EPDMS).
        best_of_n: also report the best of N sampled trajectories per scene, chosen by the scorer
            (``defaults.BEST_OF_N`` = 6 in the paper); ``None`` skips it.
        seed: seeds the best-of-N samples (each batch's draw from ``sampling_seed(seed, first scene)``,
            the caller's RNG state restored after it): equal seeds and batch sizes give equal results.
        split: which split when ``scenes`` is a path.
        batch_size: scenes scored per forward.
        max_scenes: only the first so many scenes.
        return_trajectories: also return ``"trajectories"`` ``[B, P, 3]``, ``"tokens"`` and
            ``"scene_scores"`` ``[B]`` (the mean trajectory's score per scene, for paired comparisons:
            `explorevla_rl.eval.tables.paired_difference`), and with ``best_of_n`` ``"best_scene_scores"``
            ``[B]`` (the best sample's score per scene); not JSON.

    Returns:
        ``{"version", "num_scenes", "num_invalid", <score name>, <every sub-score>, ...}`` with means in
        [0, 1] (`explorevla_rl.eval.tables.summarize`), plus ``"best_of_<N>"``: the same for the
        best-of-N rows.
    """

    if best_of_n is not None and best_of_n < 1:
        raise ValueError(f"best_of_n={best_of_n} must be >= 1 (the paper uses {defaults.BEST_OF_N}) or None")
    policy = as_policy(actor_or_policy)
    scorer = PDMScorer(version=version)
    mean_scores, best_scores, trajectories, tokens = [], [], [], []
    for index, batch, plan in planned_batches(policy, scenes, split=split, batch_size=batch_size,
                                              max_scenes=max_scenes):
        proposals = plan.to(batch.ego_pose.device, torch.float64)[:, None]  # [b, 1, P, 3]
        mean_scores.append(scorer(batch, proposals)[:, 0])  # [b]
        if best_of_n is not None:
            samples = _sampled(policy, batch, num_samples=best_of_n, scene_index=index,
                               seed=sampling_seed(seed, index[0]))  # [b, n, P, 3]
            scores = scorer(batch, samples.to(batch.ego_pose.device, torch.float64))  # [b, n]
            best_scores.append(select_best(scores)[0])  # [b]
        if return_trajectories:
            trajectories.append(plan.cpu())
            tokens.extend(list(batch.token))
    if not mean_scores:
        raise ValueError("evaluate needs at least one scene (max_scenes >= 1)")
    out: dict[str, Any] = {"version": version, **summarize(torch.cat(mean_scores), version=version)}
    if best_of_n is not None:
        out[f"best_of_{best_of_n}"] = summarize(torch.cat(best_scores), version=version)
    if return_trajectories:
        out["trajectories"] = torch.cat(trajectories)
        out["tokens"] = tokens
        out["scene_scores"] = torch.cat(mean_scores)["score"]  # [B]
        if best_of_n is not None:
            out["best_scene_scores"] = torch.cat(best_scores)["score"]  # [B]
    return out

"""Closed-loop GRPO: groups of G episodes from one start state, advantages from each episode's score.

`train_closed_loop_grpo` (``explorevla-rl grpo --env closed_loop``) reads top to bottom:

1. the parts from `explorevla_rl.training.builders` (the stage-1 model with LoRA adapters, the trajectory
   actor, `GRPOLoss`, the group advantage, AdamW, a logger) and a `ClosedLoopEnv` drawing
   ``batch_size / group_size`` training scenarios per step, each on G rows (the world seeded alike: the G
   rollouts of a group start from the same state);
2. resume from ``out_dir/checkpoints/last.pt`` when asked; evaluate the starting policy;
3. per step: seed the scenario draw and the sampling noise from ``(seed, step)``; drive every row's
   episode to its end with actions sampled from the policy (every 0.5 s), keeping each step's observation,
   action and log-prob; the episode's closed-loop score (CLS, `sim.world.ClosedLoopWorld.scores`) is the
   reward, `GroupRelativeAdvantage` turns it into one advantage per episode, given to each of its steps;
   the reference log-probs once; then ``epochs`` passes of shuffled minibatches of whole groups (all the
   steps of their episodes) through the same `GRPOLoss` as the one-step loop, with gradient clipping;
   log; checkpoint;
4. evaluate the final policy (closed loop, non-reactive, on ``eval_split``; and the open-loop PDMS of
   `training.evaluation.evaluate_on_split`), write the last checkpoint and ``summary.json``.

The loss is the mean over every (episode, step) row of the minibatch (longer episodes weigh more), one
advantage per episode. The config's reward fields (``reward``, the bonus) do not apply: the closed-loop
score is the reward. Single process; the checkpoint is the one-step loop's format (`explorevla-rl eval`
and ``closed-loop --policy`` read it).

Example:
    >>> from explorevla_rl.training.closed_loop_grpo import ClosedLoopSettings
    >>> ClosedLoopSettings().reactive, ClosedLoopSettings().duration_s
    (False, 15.0)
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from tqdm.auto import tqdm

from explorevla_rl import schema
from explorevla_rl.distributed import SharedNoisePolicy, split_seed
from explorevla_rl.envs.closed_loop import ClosedLoopEnv
from explorevla_rl.sim.source import ScenarioSet
from explorevla_rl.training import builders, guards
from explorevla_rl.training.checkpoint import load_training_state, read_training_state, save_training_state
from explorevla_rl.training.config import GRPOConfig
from explorevla_rl.training.metrics import loss_scalars
from explorevla_rl.training.resume import check_resumable, stored_config
from explorevla_rl.training.seeding import NOISE_STREAM, SHUFFLE_STREAM, seed_everything, step_seed
from explorevla_rl.training.stopwatch import Stopwatch

__all__ = ["ClosedLoopSettings", "collect_episodes", "train_closed_loop_grpo"]

_KEEP = (
    schema.IMAGE_KEY,
    schema.STATE_KEY,
    schema.COMMAND_KEY,
    schema.ACTION_KEY,
    schema.ACTION_LOG_PROB_KEY,
    schema.GROUP_ID_KEY,
    schema.SCENE_INDEX_KEY,
)
EPISODE_KEY = "episode"  # int64 [R]: the row of the env batch a step belongs to


@dataclass(frozen=True)
class ClosedLoopSettings:
    """The closed-loop world of training and of its evaluation.

    Example:
        >>> ClosedLoopSettings(reactive=True).replan_interval_s
        0.5
    """

    reactive: bool = False
    duration_s: float = 15.0
    replan_interval_s: float = 0.5
    eval_batch_size: int = 64


@torch.no_grad()
def collect_episodes(
    env: ClosedLoopEnv, policy: Callable[[TensorDictBase], TensorDictBase]
) -> tuple[TensorDictBase, dict[str, torch.Tensor]]:
    """Reset ``env`` (new scenarios) and drive every row to the end of its episode, sampling actions.

    Returns the steps the rows took (observation, action, log-prob, group and ``episode``: the row) and the
    episode scores of the rows (`sim.world.ClosedLoopWorld.scores`).

    Shapes:
        -> steps TensorDict [R] (R = the steps of all episodes), scores {name: [N]}
    """
    td = env.reset()
    steps = []
    with set_exploration_type(ExplorationType.RANDOM):
        for k in range(env.max_steps):
            alive = ~env.world.done
            if not bool(alive.any()):
                break
            td = policy(td)
            kept = td.select(*_KEEP)[alive]
            kept.set(EPISODE_KEY, alive.nonzero().flatten())
            kept.set("step", torch.full((kept.shape[0],), k, dtype=torch.int64))
            steps.append(kept)
            td = step_mdp(env.step(td), keep_other=True)
    return torch.cat(steps), env.world.scores()


def closed_loop_eval(actor: Any, config: GRPOConfig, settings: ClosedLoopSettings) -> dict[str, Any]:
    """The default evaluation: closed loop (non-reactive) and open-loop PDMS on ``config.eval_split``."""
    from explorevla_rl.eval.closed_loop import evaluate_closed_loop
    from explorevla_rl.training.evaluation import evaluate_on_split

    source = ScenarioSet(
        config.scenes,
        split=config.eval_split,
        duration_s=settings.duration_s,
        max_scenarios=config.eval_max_scenes,
    )
    closed = evaluate_closed_loop(
        actor, source, batch_size=settings.eval_batch_size, replan_interval_s=settings.replan_interval_s
    )
    closed = {k: v for k, v in closed.items() if isinstance(v, float | int) and not isinstance(v, bool)}
    return {
        **evaluate_on_split(actor, config),
        "closed_loop": closed,
        "closed_loop_cls": closed["cls"],
        "closed_loop_route_completion": closed["route_completion"],
    }


def train_closed_loop_grpo(
    config: GRPOConfig,
    *,
    scenes: Any = None,
    eval_fn: Callable[[Any, GRPOConfig], dict[str, Any]] | None = None,
    settings: ClosedLoopSettings = ClosedLoopSettings(),
) -> dict[str, Any]:
    """Run (or resume) closed-loop GRPO as configured; return the run summary (also in ``summary.json``).

    ``scenes`` (a `ScenarioSet` or scenarios) replaces ``config.train_split`` of ``config.scenes``;
    ``eval_fn(actor, config)`` replaces `closed_loop_eval`.
    """
    if config.collector_workers:
        raise ValueError(
            f"collector_workers={config.collector_workers}: closed-loop GRPO steps its world in "
            "this process; set collector_workers=0"
        )
    if config.bc_coef > 0:
        raise ValueError(
            f"bc_coef={config.bc_coef}: behaviour cloning needs a logged expert trajectory for every row, "
            "and a closed-loop episode leaves the log after its first step; set bc_coef=0 (--bc-coef 0)"
        )
    device = builders.resolve_device(config.device)
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(config.seed)
    # ---- 1. the parts
    model, normalizer = builders.build_model(config, device)
    actor = builders.build_actor(model, config)
    policy = SharedNoisePolicy(actor)
    source = (
        scenes
        if isinstance(scenes, ScenarioSet)
        else ScenarioSet(
            scenes if scenes is not None else config.scenes,
            split=None if scenes is not None else config.train_split,
            duration_s=settings.duration_s,
        )
    )
    model_hw = getattr(getattr(getattr(model, "config", None), "tokenizer", None), "image_hw", None)
    env = ClosedLoopEnv(
        source,
        num_scenes=config.scenes_per_batch,
        group_size=config.group_size,
        reactive=settings.reactive,
        replan_interval_s=settings.replan_interval_s,
        seed=config.seed,
        device=device,
        image_hw=tuple(model_hw) if model_hw is not None else None,
    )
    builders.check_model_fits_scenes(actor, env)
    if eval_fn is None:
        builders.check_split(config.scenes, config.eval_split, field="eval_split")

        def eval_fn(a: Any, c: GRPOConfig) -> dict[str, Any]:
            return closed_loop_eval(a, c, settings)

    loss_module = builders.build_loss(config, actor, reference_actor=builders.build_reference(model, config))
    advantage_module = builders.build_advantage(config)
    optimizer = builders.build_optimizer(config, model)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    logger = builders.build_logger(config)
    saved_config = stored_config(config)
    # ---- 2. resume, and the starting policy
    start_step, history, evals = 0, [], {}
    ckpt_path = config.checkpoint_path
    if config.resume and ckpt_path.exists():
        check_resumable(config, read_training_state(ckpt_path)["config"], ckpt_path)
        payload = load_training_state(ckpt_path, model=model, optimizer=optimizer, normalizer=normalizer)
        start_step = int(payload["position"]["step"])
        history = list(payload["position"].get("history", []))
        evals = dict(payload["position"].get("evals", {}))

    def checkpoint(step: int) -> Path:
        position = {"step": step, "history": history, "evals": evals, "closed_loop": asdict(settings)}
        return save_training_state(
            ckpt_path,
            model=model,
            optimizer=optimizer,
            normalizer=normalizer,
            position=position,
            config=saved_config,
        )

    def evaluate() -> dict[str, Any]:
        result = eval_fn(actor, config)
        model.train()
        return result

    model.train()
    if start_step == 0:
        evals["0"] = evaluate()
    # ---- 3. the loop
    progress = tqdm(
        total=config.steps,
        initial=start_step,
        desc="grpo (closed loop)",
        disable=not config.progress,
        dynamic_ncols=True,
    )
    groups_per_minibatch = config.minibatch_size // config.group_size
    stopped_early, step = False, start_step
    watch = Stopwatch()
    for step in range(start_step + 1, config.steps + 1):
        seed = step_seed(config.seed, step)
        env.set_seed(seed)
        policy.set_seed(split_seed(seed, NOISE_STREAM))
        watch.reset()
        with watch.phase("collect"):
            rows, scores = collect_episodes(env, policy)
        builders.apply_lr_schedule(config, optimizer, step)
        with watch.phase("update"):
            episodes = TensorDict(
                {
                    schema.REWARD_KEY: scores["cls"].float()[:, None].to(device),
                    schema.GROUP_ID_KEY: env.group_ids,
                },
                batch_size=[env.batch_size[0]],
            )
            episodes = advantage_module(episodes)
            rows.set(schema.ADVANTAGE_KEY, episodes.get(schema.ADVANTAGE_KEY)[rows.get(EPISODE_KEY)])
            loss_module.add_reference(rows)  # the reference once for every update
            outputs, grad_norms, skipped = [], [], 0
            found = guards.find_non_finite(rows)
            if found:
                warnings.warn(
                    f"{guards.describe(found, step=step)}; the batch is skipped (no update)",
                    guards.NonFiniteBatchWarning,
                    stacklevel=2,
                )
            else:
                shuffle = torch.Generator().manual_seed(split_seed(seed, SHUFFLE_STREAM))
                group_of_row = rows.get(EPISODE_KEY) // config.group_size  # [R]: the env's group index
                for _epoch in range(config.epochs):
                    order = torch.randperm(config.scenes_per_batch, generator=shuffle)
                    for chosen in order.split(groups_per_minibatch):
                        mine = torch.isin(group_of_row, chosen.to(group_of_row.device)).nonzero().flatten()
                        out = loss_module(rows[mine])
                        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
                        optimizer.zero_grad(set_to_none=True)
                        loss.backward()
                        grad_norm = torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
                        if guards.non_finite_losses(out) or not bool(torch.isfinite(grad_norm)):
                            skipped += 1
                        else:
                            optimizer.step()
                        grad_norms.append(grad_norm)
                        outputs.append(out.detach())
        scalars = {f"closed_loop/{k}": float(v.mean()) for k, v in scores.items()}
        scalars.update(
            {
                "advantage/abs_mean": float(episodes.get(schema.ADVANTAGE_KEY).abs().mean()),
                "train/steps_per_episode": rows.shape[0] / env.batch_size[0],
                "optim/skipped_updates": float(skipped),
                "perf/collect_s": watch.seconds("collect"),
                "perf/update_s": watch.seconds("update"),
            }
        )
        if outputs:
            scalars.update(loss_scalars(outputs, grad_norms))
        if config.eval_every and step % config.eval_every == 0 and step != config.steps:
            evals[str(step)] = evaluate()
        if logger is not None:
            logger.log_metrics(scalars, step=step)
        history.append({"step": step, **scalars})
        progress.update(1)
        progress.set_postfix(cls=f"{scalars['closed_loop/cls']:.3f}")
        if config.checkpoint_every and step % config.checkpoint_every == 0 and step != config.steps:
            checkpoint(step)
        if config.stop_after is not None and config.stop_after <= step - start_step and step < config.steps:
            stopped_early = True
            break
    progress.close()
    # ---- 4. the final policy
    if not stopped_early:
        evals[str(step)] = evaluate()
        checkpoint(step)
    summary = {
        "steps": step,
        "checkpoint": str(ckpt_path),
        "evals": evals,
        "history": history,
        "stopped_early": stopped_early,
        "out_dir": str(out_dir),
        "config": saved_config,
        "closed_loop": asdict(settings),
    }
    if not stopped_early:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary

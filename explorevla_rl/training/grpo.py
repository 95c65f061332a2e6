"""Stage 2: GRPO post-training of the stage-1 policy with the safety-gated exploration reward.

`train_grpo` reads top to bottom (CleanRL style):

1. build the parts (`explorevla_rl.training.builders`): the stage-1 model with LoRA adapters, the
   trajectory actor, the reward (PDMS + gated world-model bonus), the scene-replay env, the TorchRL
   `Collector`, the group advantage, `GRPOLoss`, AdamW and a TorchRL logger;
2. resume from ``out_dir/checkpoints/last.pt`` when asked;
3. evaluate the starting policy;
4. per step: seed the env's scene draw for this step, collect ``batch_size`` rows (scenes x G
   sampled trajectories, scored by the env), group-relative advantages, the reference log-probs
   (adapters off) once, then ``epochs`` passes of shuffled minibatches of whole groups with gradient
   clipping; log; evaluate every ``eval_every`` steps; checkpoint every ``checkpoint_every`` steps;
5. evaluate the final policy, write the last checkpoint and ``summary.json``.

Determinism and resume: the scene draw of step s is seeded by ``(seed, s)``; sampling and minibatch
shuffles use the torch RNG, whose state (with numpy's and Python's) is in every checkpoint, as are the
trainable parameters, the optimizer, the entropy normalizer and the step. A run killed at any point and
resumed with ``resume=True`` ends with the same parameters as an uninterrupted run with the same seed.

Example:
    >>> from explorevla_rl.training.grpo import step_seed
    >>> step_seed(0, 1) != step_seed(0, 2) != step_seed(1, 1)
    True
"""

from __future__ import annotations

import json
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from explorevla_rl import schema
from explorevla_rl.training import builders
from explorevla_rl.training.checkpoint import load_training_state, read_training_state, save_training_state
from explorevla_rl.training.config import GRPOConfig
from explorevla_rl.training.metrics import ForwardTimer, loss_scalars, reward_scalars

#: fields that must be equal for a checkpoint to be resumed by a config
RESUME_FIELDS = ("scenes", "stage1_checkpoint", "train_split", "group_size", "batch_size", "minibatch_size",
                 "epochs", "seed", "lora_rank", "lora_alpha", "lora_target_modules", "train_head", "reward",
                 "pdm_version", "safety_delta", "bonus_weight", "kl_coef", "kl_estimator", "advantage_scale",
                 "learning_rate", "weight_decay", "max_grad_norm", "clip_epsilon", "clip_epsilon_high",
                 "min_log_std")


def step_seed(seed: int, step: int) -> int:
    """The seed of step ``step``'s scene draw (distinct per (seed, step), within int64)."""
    return (int(seed) * 1_000_003 + int(step) * 7_919) % (2**62)


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA), numpy and Python's ``random``."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _saved_config(config: GRPOConfig) -> dict[str, Any]:
    """The config as stored in checkpoints, with absolute data and model paths."""
    values = config.to_dict()
    for name in ("scenes", "stage1_checkpoint"):
        values[name] = str(Path(values[name]).resolve())
    return values


def _check_resumable(config: GRPOConfig, saved: dict[str, Any], path: Path) -> None:
    mine = _saved_config(config)
    for name in RESUME_FIELDS:
        if mine.get(name) != saved.get(name):
            raise ValueError(f"cannot resume {path}: it was written with {name}={saved.get(name)!r}, this "
                             f"run has {name}={mine.get(name)!r}; resume with the same settings or choose a "
                             "new out_dir")


def _minibatch_indices(num_groups: int, group_size: int, groups_per_minibatch: int,
                       device: torch.device) -> list[torch.Tensor]:
    """Row indices of shuffled minibatches of whole groups (the torch RNG draws the order).

    Shapes: -> list of [groups_per_minibatch * group_size]
    """
    order = torch.randperm(num_groups)  # [num_groups]
    rows = order[:, None] * group_size + torch.arange(group_size)  # [num_groups, G]
    return [chunk.reshape(-1).to(device) for chunk in rows.split(groups_per_minibatch)]


def _check_groups(rows: Any, group_size: int) -> None:
    group_id = rows.get(schema.GROUP_ID_KEY).reshape(-1, group_size)  # [B, G]
    if not bool((group_id == group_id[:, :1]).all()):
        raise RuntimeError("the collected rows are not in whole adjacent groups of group_size="
                           f"{group_size}; the env must repeat each scene group_size times on adjacent rows")


def evaluate_on_split(actor: Any, config: GRPOConfig) -> dict[str, Any]:
    """The default evaluation: `explorevla_rl.eval.evaluate` on ``config.eval_split`` of ``config.scenes``."""
    from explorevla_rl.eval.evaluate import evaluate

    return evaluate(actor, config.scenes, split=config.eval_split, version=config.pdm_version,
                    max_scenes=config.eval_max_scenes)


def train_grpo(config: GRPOConfig, *, scenes: Any = None, reward: Any = None,
               eval_fn: Callable[[Any, GRPOConfig], dict[str, Any]] | None = None) -> dict[str, Any]:
    """Run (or resume) GRPO stage 2 as configured; return the run summary (also in ``summary.json``).

    Args:
        config: the run (`GRPOConfig`).
        scenes: training scenes (a `SceneDataset` or a `Scene` batch) instead of ``config.train_split``
            of ``config.scenes``.
        reward: a `RewardModule` (or reward terms) instead of the one ``config.reward`` names; its
            ``reward_terms`` must hold the entries `builders.reward_parts` reads, or pass
            ``config.reward="pdms"``-style terms.
        eval_fn: ``eval_fn(actor, config) -> dict`` instead of `evaluate_on_split`.

    Returns:
        ``{"steps", "checkpoint", "evals": {step: evaluate(...)}, "history": [per-step scalars],
        "stopped_early", "out_dir", "config"}``
    """
    device = builders.resolve_device(config.device)
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(config.seed)

    # ---- 1. the parts
    model, normalizer = builders.build_model(config, device)
    actor = builders.build_actor(model)
    if reward is None:
        reward = builders.build_reward(config, model, normalizer)
    env = builders.build_env(config, scenes, reward, device)
    eval_fn = evaluate_on_split if eval_fn is None else eval_fn
    loss_module = builders.build_loss(config, actor)
    advantage_module = builders.build_advantage(config)
    optimizer = builders.build_optimizer(config, model)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    logger = builders.build_logger(config)

    # ---- 2. resume
    start_step, history, evals = 0, [], {}
    ckpt_path = config.checkpoint_path
    resume_payload = None
    if config.resume and ckpt_path.exists():
        resume_payload = read_training_state(ckpt_path)
        _check_resumable(config, resume_payload["config"], ckpt_path)
        start_step = int(resume_payload["position"]["step"])
    collector = builders.build_collector(config, env, actor, num_steps=max(config.steps - start_step, 1))
    if resume_payload is not None:  # after the collector is built: its first reset must not move the RNGs
        payload = load_training_state(ckpt_path, model=model, optimizer=optimizer, normalizer=normalizer)
        history = list(payload["position"].get("history", []))
        evals = dict(payload["position"].get("evals", {}))

    def checkpoint(step: int) -> Path:
        position = {"step": step, "frames": step * config.batch_size, "history": history, "evals": evals}
        return save_training_state(ckpt_path, model=model, optimizer=optimizer, normalizer=normalizer,
                                   position=position, config=_saved_config(config))

    # ---- 3. the starting policy
    model.train()
    if start_step == 0:
        evals["0"] = eval_fn(actor, config)
        model.train()

    # ---- 4. the loop
    timer = ForwardTimer(actor)
    groups_per_minibatch = config.minibatch_size // config.group_size
    progress = tqdm(total=config.steps, initial=start_step, desc="grpo", disable=not config.progress,
                    dynamic_ncols=True)
    running_reward = None
    iterator = iter(collector)
    stopped_early = False
    step = start_step
    for step in range(start_step + 1, config.steps + 1):
        # collect: B scenes x G sampled trajectories, each scored by the env's reward
        env.set_seed(step_seed(config.seed, step))
        timer.reset()
        t0 = time.perf_counter()
        batch = next(iterator)
        collect_s = time.perf_counter() - t0
        sample_s = timer.seconds
        rows = batch.reshape(-1)  # [N, 1] -> [N]
        _check_groups(rows, config.group_size)

        # group-relative advantages; the reference policy's log-probs once for all epochs
        t1 = time.perf_counter()
        rows = advantage_module(rows)
        if config.kl_coef > 0 and config.kl_estimator == "k3":
            rows.set(schema.REF_ACTION_LOG_PROB_KEY, loss_module.reference_log_prob(rows))

        # K epochs of minibatches of whole groups
        outputs, grad_norms, skipped = [], [], 0
        for _epoch in range(config.epochs):
            for index in _minibatch_indices(config.scenes_per_batch, config.group_size, groups_per_minibatch,
                                            rows.device):
                out = loss_module(rows[index])
                loss = sum(value for key, value in out.items() if key.startswith("loss_"))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
                if bool(torch.isfinite(grad_norm)):
                    optimizer.step()
                else:  # an overflowing ratio or KL: skip the update rather than write NaN into the adapters
                    skipped += 1
                grad_norms.append(grad_norm)
                outputs.append(out.detach())
        collector.update_policy_weights_()
        update_s = time.perf_counter() - t1

        # log
        quality, bonus = builders.reward_parts(config, rows.get(schema.REWARD_TERMS_KEY))
        scalars = {**reward_scalars(rows, quality=quality, bonus=bonus), **loss_scalars(outputs, grad_norms),
                   "optim/learning_rate": float(optimizer.param_groups[0]["lr"]),
                   "optim/skipped_updates": float(skipped),
                   "perf/collect_s": collect_s, "perf/sample_s": sample_s,
                   "perf/env_s": max(collect_s - sample_s, 0.0), "perf/update_s": update_s,
                   "perf/scenes_per_s": config.scenes_per_batch / max(collect_s + update_s, 1e-9)}
        if config.eval_every and step % config.eval_every == 0 and step != config.steps:
            evals[str(step)] = eval_fn(actor, config)
            model.train()
            scalars.update({f"eval/{k}": v for k, v in evals[str(step)].items() if isinstance(v, float)})
        if logger is not None:
            logger.log_metrics(scalars, step=step)
        history.append({"step": step, **scalars})
        running_reward = scalars["reward/total"] if running_reward is None else (
            0.9 * running_reward + 0.1 * scalars["reward/total"])
        progress.update(1)
        progress.set_postfix(reward=f"{running_reward:.3f}", kl=f"{scalars.get('policy/kl_ref', 0.0):.2e}")

        if config.checkpoint_every and step % config.checkpoint_every == 0 and step != config.steps:
            checkpoint(step)
        if config.stop_after is not None and step - start_step >= config.stop_after and step < config.steps:
            stopped_early = True  # like a kill: no final evaluation, no checkpoint beyond the periodic ones
            break
    progress.close()
    timer.remove()
    collector.shutdown()

    # ---- 5. the final policy
    if not stopped_early:
        evals[str(step)] = eval_fn(actor, config)
        if logger is not None:
            logger.log_metrics({f"eval/{k}": v for k, v in evals[str(step)].items() if isinstance(v, float)},
                               step=step)
        checkpoint(step)
    summary = {"steps": step, "checkpoint": str(ckpt_path), "evals": evals, "history": history,
               "stopped_early": stopped_early, "out_dir": str(out_dir), "config": _saved_config(config)}
    if not stopped_early:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary

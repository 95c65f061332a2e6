"""Stage 2: GRPO post-training of the stage-1 policy with the safety-gated exploration reward.

`train_grpo` reads top to bottom (CleanRL style):

1. build the parts (`explorevla_rl.training.builders`): the stage-1 model with LoRA adapters, the
   trajectory actor, the reward (PDMS + gated world-model bonus), the scene-replay env, the TorchRL
   collector, the group advantage, `GRPOLoss`, AdamW and a TorchRL logger;
2. resume from ``out_dir/checkpoints/last.pt`` when asked;
3. evaluate the starting policy;
4. per step: seed the step's scene draw and sampling noise, collect ``batch_size`` rows (scenes x G
   sampled trajectories, scored by the env), check them for NaN/inf (a bad batch is skipped and
   counted), group-relative advantages, the reference log-probs (adapters off) once, then ``epochs``
   passes of shuffled minibatches of whole groups with gradient clipping; log; evaluate every
   ``eval_every`` steps; checkpoint every ``checkpoint_every`` steps;
5. evaluate the final policy, write the last checkpoint and ``summary.json``.

Determinism and resume: step s draws its scenes, its sampling noise and its minibatch order from
generators seeded by ``(seed, s)`` alone (`step_seed`, `explorevla_rl.distributed.split_seed`), never from
the global torch RNG, so evaluation does not change training and a resumed run draws what an
uninterrupted one draws. Checkpoints also hold the trainable parameters, the optimizer, the entropy
normalizer, the RNG states and the step. A run killed at any point and resumed with ``resume=True`` ends
with the same parameters as an uninterrupted run with the same seed.

Data parallel (``torchrun --nproc_per_node=W``, see docs/distributed.md): ``batch_size`` and
``minibatch_size`` stay the run's totals. Every rank draws the step's scenes and noise for the whole batch
and collects and scores its contiguous share (whole groups); the rows are gathered, so advantages and
reward metrics are those of the whole batch; each minibatch's groups are split evenly over the ranks and
`DistributedDataParallel` averages the gradients, which equals the one-process minibatch gradient;
gradients are clipped after the average. Rank 0 evaluates, logs and writes checkpoints; every rank loads
them. A W-rank run ends with the parameters of a one-process run, up to float rounding. The loop reaches
the other ranks only through its `distributed.Runtime` (whose collectives are the identity in one
process) and times a step's phases (``collect``, ``sample``, ``update``, ``comm``) with one `Stopwatch`.

Example:
    >>> from explorevla_rl.training.grpo import step_seed
    >>> step_seed(0, 1) != step_seed(0, 2) != step_seed(1, 1)
    True
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from tqdm.auto import tqdm

from explorevla_rl import distributed, schema
from explorevla_rl.rewards.base import group_size_of
from explorevla_rl.training import builders, guards
from explorevla_rl.training.checkpoint import load_training_state, read_training_state, save_training_state
from explorevla_rl.training.config import GRPOConfig
from explorevla_rl.training.evaluation import evaluate_on_split
from explorevla_rl.training.metrics import (
    ForwardTimer,
    exploration_scalars,
    loss_scalars,
    perf_scalars,
    reward_scalars,
)
from explorevla_rl.training.resume import check_resumable, stored_config
from explorevla_rl.training.seeding import (
    NOISE_STREAM,
    PROBE_STREAM,
    SHUFFLE_STREAM,
    seed_everything,
    step_seed,
)
from explorevla_rl.training.stopwatch import Stopwatch


def _check_world_size(config: GRPOConfig, world_size: int) -> None:
    """Every rank holds whole groups of every collection and of every minibatch (checked before any work)."""
    if world_size == 1:
        return
    groups_per_minibatch = config.minibatch_size // config.group_size
    if config.scenes_per_batch % world_size:
        raise ValueError(f"batch_size={config.batch_size} holds {config.scenes_per_batch} groups of "
                         f"group_size={config.group_size}, which {world_size} ranks cannot share evenly; set "
                         f"batch_size to a multiple of {world_size * config.group_size} or change the number "
                         "of processes")
    if groups_per_minibatch % world_size:
        raise ValueError(f"minibatch_size={config.minibatch_size} holds {groups_per_minibatch} groups, which "
                         f"{world_size} ranks cannot share evenly; set minibatch_size to a multiple of "
                         f"{world_size * config.group_size} or change the number of processes")


def _local_config(config: GRPOConfig, world_size: int) -> GRPOConfig:
    """This rank's share of a collection: ``batch_size / W`` rows (the env and the collector use it)."""
    if world_size == 1:
        return config
    return config.replace(batch_size=config.batch_size // world_size,
                          minibatch_size=config.minibatch_size // world_size)


def _minibatch_indices(num_groups: int, group_size: int, groups_per_minibatch: int, device: torch.device,
                       generator: torch.Generator | None = None) -> list[torch.Tensor]:
    """Row indices of shuffled minibatches of whole groups (``generator`` draws the order).

    Shapes: -> list of [groups_per_minibatch * group_size]
    """
    order = torch.randperm(num_groups, generator=generator)  # [num_groups]
    rows = order[:, None] * group_size + torch.arange(group_size)  # [num_groups, G]
    return [chunk.reshape(-1).to(device) for chunk in rows.split(groups_per_minibatch)]


def _check_groups(rows: TensorDictBase, group_size: int) -> None:
    """The one check of a collected batch's group layout: whole adjacent groups of ``group_size`` rows."""
    try:
        found = group_size_of(rows)
    except ValueError as err:
        raise RuntimeError(f"the collected rows are not in whole adjacent groups of group_size="
                           f"{group_size}; the env must repeat each scene group_size times on adjacent rows "
                           f"({err})") from err
    if found != group_size:
        raise RuntimeError(f"the collected rows are in groups of {found} rows, the run's group_size is "
                           f"{group_size}; the env must repeat each scene group_size times on adjacent rows")


def _non_finite_batch(rows: TensorDictBase, *, step: int, runtime: distributed.Runtime) -> bool:
    """True (on every rank alike: the rows are the same) when an entry of the batch is NaN or inf; rank 0
    warns with the step, the key and the first bad rows."""
    found = guards.find_non_finite(rows)
    bad = runtime.any(bool(found))
    if bad and runtime.is_main and found:
        message = guards.describe(found, step=step)
        warnings.warn(f"{message}; the batch is skipped (no update) and counted in train/skipped_batches",
                      guards.NonFiniteBatchWarning, stacklevel=4)
    return bad


def _reduce_loss_outputs(outputs: Sequence[TensorDictBase], runtime: distributed.Runtime
                         ) -> list[TensorDictBase]:
    """The per-update loss outputs of the whole minibatch from each rank's share (equal row counts).

    Means are averaged over ranks, ``ratio_max`` is the maximum and ``ess`` is recombined from each
    share's ratio mean and ESS (`distributed.combine_ess`). One all-reduce per statistic kind per step.
    """
    if not runtime.enabled or not outputs:
        return list(outputs)
    world_size = runtime.world_size
    keys = sorted(outputs[0].keys())
    values = torch.stack([torch.stack([o.get(k).detach().double().reshape(()) for k in keys])
                          for o in outputs])  # [U, K]
    means = runtime.all_reduce(values, op="sum") / world_size
    maxima = runtime.all_reduce(values, op="max")
    reduced = []
    for u in range(len(outputs)):
        out = dict(zip(keys, means[u]))
        if "ratio_max" in out:
            out["ratio_max"] = maxima[u, keys.index("ratio_max")]
        reduced.append(out)
    if "ess" in keys and "ratio_mean" in keys:
        m, e = values[:, keys.index("ratio_mean")], values[:, keys.index("ess")]
        sums = runtime.all_reduce(torch.stack([m, m.square() / e], dim=-1), op="sum")  # [U, 2]
        for u, out in enumerate(reduced):
            out["ess"] = sums[u, 0].square() / (world_size * sums[u, 1])
    return [TensorDict(out, batch_size=[]) for out in reduced]


def _sync_running_normalizer(normalizer: Any, runtime: distributed.Runtime) -> None:
    """Average a running-mode entropy normalizer's bounds over ranks (each moved them with its own rows)."""
    if not runtime.enabled or getattr(normalizer, "mode", None) != "running" or not normalizer.calibrated:
        return
    bounds = runtime.all_reduce(torch.tensor([normalizer.low, normalizer.high], dtype=torch.float64))
    normalizer.low, normalizer.high = (float(v) for v in bounds / runtime.world_size)


def _update(config: GRPOConfig, rows: TensorDictBase, *, loss_fn: Callable[[TensorDictBase], TensorDictBase],
            optimizer: torch.optim.Optimizer, params: list[torch.Tensor], shuffle: torch.Generator, step: int,
            runtime: distributed.Runtime) -> tuple[list[TensorDictBase], list[torch.Tensor], int]:
    """``epochs`` passes of shuffled minibatches of whole groups; returns the (rank-reduced) loss outputs,
    the gradient norms and the number of skipped updates.

    Each minibatch's groups are split evenly over the ranks (`Runtime.minibatch_rows`); a non-finite loss
    on any rank or a non-finite averaged gradient skips the update on every rank.

    Shapes:
        rows [N] (the whole batch, with advantages) -> outputs: one scalar TensorDict per update
    """
    outputs, grad_norms, skipped = [], [], 0
    for _epoch in range(config.epochs):
        for index in _minibatch_indices(config.scenes_per_batch, config.group_size,
                                        config.minibatch_size // config.group_size, rows.device, shuffle):
            out = loss_fn(rows[runtime.minibatch_rows(index, group_size=config.group_size)])
            loss = sum(value for key, value in out.items() if key.startswith("loss_"))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # under DDP the gradients are averaged over the ranks here
            grad_norm = torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
            bad_loss = guards.non_finite_losses(out)
            if bad_loss:
                message = guards.describe(bad_loss, step=step, what="loss outputs")
                where = f" on rank {runtime.rank}" if runtime.enabled else ""
                warnings.warn(f"{message}{where}; the update is skipped (optim/skipped_updates)",
                              guards.NonFiniteBatchWarning, stacklevel=4)
            if runtime.any(bool(bad_loss)) or not bool(torch.isfinite(grad_norm)):
                skipped += 1  # an overflowing ratio or KL: never write NaN into the adapters
            else:
                optimizer.step()
            grad_norms.append(grad_norm)
            outputs.append(out.detach())
    return _reduce_loss_outputs(outputs, runtime), grad_norms, skipped


def train_grpo(config: GRPOConfig, *, scenes: Any = None, reward: Any = None,
               eval_fn: Callable[[Any, GRPOConfig], dict[str, Any]] | None = None,
               backend: str = "auto", actor: nn.Module | None = None,
               reference_actor: nn.Module | None = None) -> dict[str, Any]:
    """Run (or resume) GRPO stage 2 as configured; return the run summary (also in ``summary.json``).

    Under ``torchrun`` (``WORLD_SIZE > 1``) the ranks train one policy together (module docstring);
    a process group already initialised by the caller is used as it is.

    Args:
        config: the run (`GRPOConfig`); ``batch_size`` and ``minibatch_size`` are totals over all ranks.
        scenes: training scenes (a `SceneDataset` or a `Scene` batch) instead of ``config.train_split``
            of ``config.scenes``.
        reward: a `RewardModule` (or reward terms) instead of the one ``config.reward`` names; any
            terms train (`RewardModule.parts` finds their quality and bonus parts for the diagnostics).
        eval_fn: ``eval_fn(actor, config) -> dict`` instead of `evaluate_on_split` (run on rank 0 only).
        backend: ``torch.distributed`` backend under torchrun: ``"auto"`` (NCCL on CUDA, gloo on CPU),
            ``"gloo"`` or ``"nccl"``.
        actor: your own policy (a TorchRL ``ProbabilisticActor`` reading the env's observation keys and
            writing ``"action"`` ``[N, 8, 3]`` and ``"action_log_prob"``, an ``Independent(Normal)``
            distribution such as TorchRL's ``IndependentNormal``) instead of the stage-1 model with LoRA
            adapters: every parameter that requires grad trains, and the loop's checkpoints, resume,
            guards, metrics and evaluation work as for the built-in policy (docs/custom_policy.md).
            ``config.stage1_checkpoint`` is then only read for a reward with the exploration bonus.
        reference_actor: the KL reference for ``actor`` (e.g. a frozen copy of it before training); needed
            when ``kl_coef > 0`` and ``actor`` has no LoRA adapters to disable.

    Returns:
        ``{"steps", "checkpoint", "evals": {step: evaluate(...)}, "probes": {step: ProbeSet(...)},
        "history": [per-step scalars], "stopped_early", "out_dir", "config"}``
    """
    if config.env == "closed_loop":  # multi-step episodes in the closed-loop world: a loop of its own
        from explorevla_rl.training.closed_loop_grpo import train_closed_loop_grpo

        return train_closed_loop_grpo(config, scenes=scenes, eval_fn=eval_fn)
    device = builders.resolve_device(config.device)
    if actor is not None or reference_actor is not None:
        builders.check_own_actor(config, actor, reference_actor)
    with distributed.distributed_session(backend=backend, device=device) as dist_info:
        _check_world_size(config, dist_info.world_size)
        return _train(config, dist_info, distributed.rank_device(device, dist_info.local_rank), scenes=scenes,
                      reward=reward, eval_fn=eval_fn, actor=actor, reference_actor=reference_actor)


@dataclass
class _Parts:
    """What a GRPO run is made of, built by `_build_parts` (phase 1 of `_train`)."""

    model: nn.Module  # what trains and is checkpointed (the stage-1 model, or the caller's own policy)
    normalizer: Any  # the entropy normalizer the reward uses (checkpointed); None for a caller's own policy
    actor: nn.Module  # the policy that is evaluated
    env: Any
    policy: nn.Module  # what the collector samples with
    eval_fn: Callable[[Any, GRPOConfig], dict[str, Any]]
    loss_module: Any
    loss_fn: Callable[[TensorDictBase], TensorDictBase]  # the loss whose backward gives the whole gradient
    advantage_module: Any
    optimizer: torch.optim.Optimizer
    logger: Any  # rank 0 only
    probe: Any  # rank 0 only, when config.probe_every


def _build_parts(config: GRPOConfig, runtime: distributed.Runtime, device: torch.device, *, scenes: Any,
                 reward: Any, eval_fn: Callable[[Any, GRPOConfig], dict[str, Any]] | None,
                 actor: nn.Module | None, reference_actor: nn.Module | None) -> _Parts:
    """The parts of the run in a fixed order (the global RNG that seeds the model is drawn in this order)."""
    local = _local_config(config, runtime.world_size)
    if actor is None:  # the stage-1 model with LoRA adapters
        model, normalizer = builders.build_model(config, device)
        actor = builders.build_actor(model, config)
        reference_actor = builders.build_reference(model, config)  # None: the adapters disabled
        if reward is None:
            reward = builders.build_reward(config, model, normalizer)
    else:  # the caller's own policy: it is the model that trains and is checkpointed
        model, normalizer = actor.to(device), None
        reference_actor = None if reference_actor is None else reference_actor.to(device)
        if reward is None:
            reward = builders.build_worker_reward(config, device)
    env = builders.build_env(local, scenes, reward, device, shard=runtime.shard)
    # collected in this process: the noise (and every rank's scenes) drawn per step for the whole batch;
    # collector workers seed their own draws
    in_process = config.collector_workers == 0
    policy = runtime.sampling_policy(actor, env=env, seed=config.seed) if in_process else actor
    if eval_fn is None:  # the default evaluation's split is checked before any work
        builders.check_split(config.scenes, config.eval_split, field="eval_split")
        eval_fn = evaluate_on_split
    loss_module = builders.build_loss(config, actor, reference_actor=reference_actor)
    loss_fn = runtime.data_parallel(loss_module)
    advantage_module = builders.build_advantage(config)
    optimizer = builders.build_optimizer(config, model)
    logger = builders.build_logger(config) if runtime.is_main else None
    probe = None
    if config.probe_every and runtime.is_main:
        probe_seed = distributed.split_seed(config.seed, PROBE_STREAM)
        probe = builders.build_probe(config, env, device, seed=probe_seed)
    return _Parts(model=model, normalizer=normalizer, actor=actor, env=env, policy=policy, eval_fn=eval_fn,
                  loss_module=loss_module, loss_fn=loss_fn, advantage_module=advantage_module,
                  optimizer=optimizer, logger=logger, probe=probe)


class _Learned(NamedTuple):
    """What a step learned from its batch (`_learn`)."""

    rows: TensorDictBase  # [N] every rank's rows, with advantages unless the batch was skipped
    outputs: list[TensorDictBase]  # the rank-reduced loss outputs, one per minibatch update
    grad_norms: list[torch.Tensor]  # the pre-clip gradient norm of each update
    skipped_updates: int
    batch_skipped: bool  # NaN/inf in the batch: no update was tried


def _learn(config: GRPOConfig, parts: _Parts, local_rows: TensorDictBase, *, step: int, seed: int,
           runtime: distributed.Runtime) -> _Learned:
    """One step's learning from this rank's collected rows: the reference once for all epochs (on this
    rank's rows), then on every rank's rows a NaN/inf check (a bad batch is skipped by every rank alike),
    the group-relative advantages and the `_update` passes.

    Shapes:
        local_rows [n] -> rows [N]
    """
    parts.loss_module.add_reference(local_rows)  # once for all epochs, on this rank's rows
    rows = runtime.gather_rows(local_rows)  # [N]
    _sync_running_normalizer(parts.normalizer, runtime)
    if _non_finite_batch(rows, step=step, runtime=runtime):
        return _Learned(rows, [], [], 0, True)
    rows = parts.advantage_module(rows)  # group-relative, on the whole batch
    shuffle = torch.Generator().manual_seed(distributed.split_seed(seed, SHUFFLE_STREAM))
    params = [p for group in parts.optimizer.param_groups for p in group["params"]]
    outputs, grad_norms, skipped = _update(config, rows, loss_fn=parts.loss_fn, optimizer=parts.optimizer,
                                           params=params, shuffle=shuffle, step=step, runtime=runtime)
    return _Learned(rows, outputs, grad_norms, skipped, False)


def _step_scalars(config: GRPOConfig, parts: _Parts, learned: _Learned, *, skipped_batches: int
                  ) -> dict[str, float]:
    """The step's reward, exploration, loss and optimiser scalars (docs/metrics.md, "Training scalars")."""
    rows = learned.rows
    quality, bonus = parts.env.reward_module.parts(rows.get(schema.REWARD_TERMS_KEY))
    return {**reward_scalars(rows, quality=quality, bonus=bonus),
            **exploration_scalars(rows, group_size=config.group_size),
            **(loss_scalars(learned.outputs, learned.grad_norms) if learned.outputs else {}),
            "optim/learning_rate": float(parts.optimizer.param_groups[0]["lr"]),
            "optim/skipped_updates": float(learned.skipped_updates),
            "train/skipped_batches": float(skipped_batches)}


def _train(config: GRPOConfig, dist_info: distributed.DistInfo, device: torch.device, *, scenes: Any,
           reward: Any, eval_fn: Callable[[Any, GRPOConfig], dict[str, Any]] | None,
           actor: nn.Module | None = None, reference_actor: nn.Module | None = None) -> dict[str, Any]:
    watch = Stopwatch()  # a step's phases: collect (the policy's "sample" inside), update (the "comm" inside)
    runtime = distributed.runtime_for(dist_info, device=device, timer=watch.phase)
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(config.seed)

    # ---- 1. the parts
    parts = _build_parts(config, runtime, device, scenes=scenes, reward=reward, eval_fn=eval_fn, actor=actor,
                         reference_actor=reference_actor)
    model, env, policy, logger = parts.model, parts.env, parts.policy, parts.logger

    # ---- 2. resume
    start_step, history, evals, probes = 0, [], {}, {}
    ckpt_path = config.checkpoint_path
    resume_payload = None
    if runtime.broadcast(config.resume and ckpt_path.exists()):  # rank 0's view decides
        resume_payload = read_training_state(ckpt_path)
        check_resumable(config, resume_payload["config"], ckpt_path)
        start_step = int(resume_payload["position"]["step"])
    collector = builders.build_collector(_local_config(config, runtime.world_size), env, policy,
                                         num_steps=max(config.steps - start_step, 1))
    try:
        if resume_payload is not None:  # after the collector is built: its first reset must not move the RNGs
            payload = load_training_state(ckpt_path, model=model, optimizer=parts.optimizer,
                                          normalizer=parts.normalizer)
            history = list(payload["position"].get("history", []))
            evals = dict(payload["position"].get("evals", {}))
            probes = dict(payload["position"].get("probes", {}))
        skipped_batches = int(history[-1].get("train/skipped_batches", 0)) if history else 0

        def checkpoint(step: int) -> Path:
            if runtime.is_main:  # atomic write by rank 0; the others wait so that nobody runs ahead of it
                position = {"step": step, "frames": step * config.batch_size, "history": history,
                            "evals": evals, "probes": probes}
                save_training_state(ckpt_path, model=model, optimizer=parts.optimizer,
                                    normalizer=parts.normalizer, position=position,
                                    config=stored_config(config))
            runtime.barrier()
            return ckpt_path

        def evaluate() -> dict[str, Any]:
            result = parts.eval_fn(parts.actor, config) if runtime.is_main else None
            model.train()
            return runtime.broadcast(result)

        def run_probe(step: int) -> dict[str, float]:
            result = parts.probe(parts.actor) if parts.probe is not None else None
            model.train()
            probes[str(step)] = runtime.broadcast(result)
            return probes[str(step)]

        # ---- 3. the starting policy
        model.train()
        if start_step == 0:
            evals["0"] = evaluate()
            if config.probe_every:
                run_probe(0)
                if logger is not None:
                    logger.log_metrics(probes["0"], step=0)

        # ---- 4. the loop
        timer = ForwardTimer(policy)
        progress = tqdm(total=config.steps, initial=start_step, desc="grpo",
                        disable=not (config.progress and runtime.is_main), dynamic_ncols=True)
        running_reward = None
        iterator = iter(collector)
        stopped_early = False
        step = start_step
        for step in range(start_step + 1, config.steps + 1):
            # collect: this rank's share of the B scenes x G sampled trajectories, scored by the env
            seed = step_seed(config.seed, step)
            builders.seed_collection(env, collector, seed)
            if isinstance(policy, distributed.SharedNoisePolicy):
                policy.set_seed(distributed.split_seed(seed, NOISE_STREAM))
            watch.reset()
            timer.reset()
            with watch.phase("collect"):
                batch = next(iterator)
            watch.add("sample", timer.seconds)
            local_rows = batch.reshape(-1)  # [n, 1] -> [n]
            _check_groups(local_rows, config.group_size)

            # update: advantages and minibatch passes on every rank's rows
            builders.apply_lr_schedule(config, parts.optimizer, step)
            with watch.phase("update"):
                learned = _learn(config, parts, local_rows, step=step, seed=seed, runtime=runtime)
                collector.update_policy_weights_()
            skipped_batches += int(learned.batch_skipped)

            # log, probe, evaluate
            scalars = {**_step_scalars(config, parts, learned, skipped_batches=skipped_batches),
                       **perf_scalars(watch, scenes=config.scenes_per_batch)}
            if config.probe_every and (step % config.probe_every == 0 or step == config.steps):
                scalars.update(run_probe(step))
            if config.eval_every and step % config.eval_every == 0 and step != config.steps:
                evals[str(step)] = evaluate()
                scalars.update({f"eval/{k}": v for k, v in evals[str(step)].items() if isinstance(v, float)})
            if logger is not None:
                logger.log_metrics(scalars, step=step)
            history.append({"step": step, **scalars})
            total = scalars["reward/total"]
            running_reward = total if running_reward is None else 0.9 * running_reward + 0.1 * total
            progress.update(1)
            kl_ref = scalars.get("policy/kl_ref", 0.0)
            progress.set_postfix(reward=f"{running_reward:.3f}", kl=f"{kl_ref:.2e}")

            if config.checkpoint_every and step % config.checkpoint_every == 0 and step != config.steps:
                checkpoint(step)
            stop = config.stop_after is not None and config.stop_after <= step - start_step
            if stop and step < config.steps:
                stopped_early = True  # like a kill: no final evaluation, no checkpoint past the periodic ones
                break
        progress.close()
        timer.remove()
    finally:
        collector.shutdown()

    # ---- 5. the final policy
    if not stopped_early:
        evals[str(step)] = evaluate()
        if logger is not None:
            logger.log_metrics({f"eval/{k}": v for k, v in evals[str(step)].items() if isinstance(v, float)},
                               step=step)
        checkpoint(step)
    summary = {"steps": step, "checkpoint": str(ckpt_path), "evals": evals, "probes": probes,
               "history": history,
               "stopped_early": stopped_early, "out_dir": str(out_dir), "config": stored_config(config)}
    if not stopped_early and runtime.is_main:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary

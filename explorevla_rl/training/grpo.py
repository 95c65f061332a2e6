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
them. A W-rank run ends with the parameters of a one-process run, up to float rounding.

Example:
    >>> from explorevla_rl.training.grpo import step_seed
    >>> step_seed(0, 1) != step_seed(0, 2) != step_seed(1, 1)
    True
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from tqdm.auto import tqdm

from explorevla_rl import distributed, schema
from explorevla_rl.training import builders, guards
from explorevla_rl.training.checkpoint import load_training_state, read_training_state, save_training_state
from explorevla_rl.training.config import GRPOConfig
from explorevla_rl.training.evaluation import evaluate_on_split
from explorevla_rl.training.metrics import ForwardTimer, exploration_scalars, loss_scalars, reward_scalars
from explorevla_rl.training.resume import check_resumable, stored_config
from explorevla_rl.training.seeding import (
    NOISE_STREAM,
    PROBE_STREAM,
    SHUFFLE_STREAM,
    seed_everything,
    step_seed,
)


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


def _check_groups(rows: Any, group_size: int) -> None:
    group_id = rows.get(schema.GROUP_ID_KEY).reshape(-1, group_size)  # [B, G]
    if not bool((group_id == group_id[:, :1]).all()):
        raise RuntimeError("the collected rows are not in whole adjacent groups of group_size="
                           f"{group_size}; the env must repeat each scene group_size times on adjacent rows")


class _LossTerms(nn.Module):
    """The loss as a module returning a dict of tensors (what `DistributedDataParallel` wraps)."""

    def __init__(self, loss_module: nn.Module) -> None:
        super().__init__()
        self.loss_module = loss_module

    def forward(self, rows: TensorDictBase) -> dict[str, torch.Tensor]:
        return dict(self.loss_module(rows).items())


def _reduce_loss_outputs(outputs: Sequence[TensorDictBase], world_size: int) -> list[TensorDictBase]:
    """The per-update loss outputs of the whole minibatch from each rank's share (equal row counts).

    Means are averaged over ranks, ``ratio_max`` is the maximum and ``ess`` is recombined from each
    share's ratio mean and ESS (`distributed.combine_ess`). One all-reduce per statistic kind per step.
    """
    if world_size == 1 or not outputs:
        return list(outputs)
    keys = sorted(outputs[0].keys())
    values = torch.stack([torch.stack([o.get(k).detach().double().reshape(()) for k in keys])
                          for o in outputs])  # [U, K]
    means = distributed.all_reduce(values, op="sum") / world_size
    maxima = distributed.all_reduce(values, op="max")
    reduced = []
    for u in range(len(outputs)):
        out = dict(zip(keys, means[u]))
        if "ratio_max" in out:
            out["ratio_max"] = maxima[u, keys.index("ratio_max")]
        reduced.append(out)
    if "ess" in keys and "ratio_mean" in keys:
        m, e = values[:, keys.index("ratio_mean")], values[:, keys.index("ess")]
        sums = distributed.all_reduce(torch.stack([m, m.square() / e], dim=-1), op="sum")  # [U, 2]
        for u, out in enumerate(reduced):
            out["ess"] = sums[u, 0].square() / (world_size * sums[u, 1])
    return [TensorDict(out, batch_size=[]) for out in reduced]


def _sync_running_normalizer(normalizer: Any, world_size: int) -> None:
    """Average a running-mode entropy normalizer's bounds over ranks (each moved them with its own rows)."""
    if world_size == 1 or getattr(normalizer, "mode", None) != "running" or not normalizer.calibrated:
        return
    bounds = distributed.all_reduce(torch.tensor([normalizer.low, normalizer.high], dtype=torch.float64))
    normalizer.low, normalizer.high = (float(v) for v in bounds / world_size)


def _update(config: GRPOConfig, rows: TensorDictBase, *, loss_fn: Callable[[TensorDictBase], TensorDictBase],
            optimizer: torch.optim.Optimizer, params: list[torch.Tensor], shuffle: torch.Generator, step: int,
            dist_info: distributed.DistInfo, device: torch.device,
            ) -> tuple[list[TensorDictBase], list[torch.Tensor], int, float]:
    """``epochs`` passes of shuffled minibatches of whole groups; returns the (rank-reduced) loss outputs,
    the gradient norms, the number of skipped updates and the seconds spent in explicit collectives.

    Each minibatch's groups are split evenly over the ranks (`distributed.rank_minibatch_rows`); a
    non-finite loss on any rank or a non-finite averaged gradient skips the update on every rank.

    Shapes:
        rows [N] (the whole batch, with advantages) -> outputs: one scalar TensorDict per update
    """
    rank, world = dist_info.rank, dist_info.world_size
    outputs, grad_norms, skipped, comm_s = [], [], 0, 0.0
    for _epoch in range(config.epochs):
        for index in _minibatch_indices(config.scenes_per_batch, config.group_size,
                                        config.minibatch_size // config.group_size, rows.device, shuffle):
            mine = distributed.rank_minibatch_rows(index, group_size=config.group_size, rank=rank,
                                                   world_size=world)
            out = loss_fn(rows[mine])
            loss = sum(value for key, value in out.items() if key.startswith("loss_"))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # under DDP the gradients are averaged over the ranks here
            grad_norm = torch.nn.utils.clip_grad_norm_(params, config.max_grad_norm)
            bad_loss = guards.non_finite_losses(out)
            if bad_loss:
                message = guards.describe(bad_loss, step=step, what="loss outputs")
                where = f" on rank {rank}" if world > 1 else ""
                warnings.warn(f"{message}{where}; the update is skipped (optim/skipped_updates)",
                              guards.NonFiniteBatchWarning, stacklevel=3)
            tc = time.perf_counter()
            bad_update = distributed.any_rank(bool(bad_loss), device=device)
            comm_s += time.perf_counter() - tc
            if bad_update or not bool(torch.isfinite(grad_norm)):
                skipped += 1  # an overflowing ratio or KL: never write NaN into the adapters
            else:
                optimizer.step()
            grad_norms.append(grad_norm)
            outputs.append(out.detach())
    tc = time.perf_counter()
    outputs = _reduce_loss_outputs(outputs, world)
    return outputs, grad_norms, skipped, comm_s + time.perf_counter() - tc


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


def _train(config: GRPOConfig, dist_info: distributed.DistInfo, device: torch.device, *, scenes: Any,
           reward: Any, eval_fn: Callable[[Any, GRPOConfig], dict[str, Any]] | None,
           actor: nn.Module | None = None, reference_actor: nn.Module | None = None) -> dict[str, Any]:
    world, rank, main = dist_info.world_size, dist_info.rank, dist_info.is_main
    local = _local_config(config, world)
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(config.seed)

    # ---- 1. the parts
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
    env = builders.build_env(local, scenes, reward, device, shard=dist_info.shard)
    in_process = config.collector_workers == 0
    if in_process and world > 1:  # every rank draws the step's whole batch of scenes and keeps its share
        env.sampler = distributed.StepShardSampler(len(env.source), batch_size=local.scenes_per_batch,
                                                   rank=rank, world_size=world, seed=config.seed)
    # in-process sampling noise comes from a per-step generator (collector workers seed their own)
    policy = distributed.SharedNoisePolicy(actor, rank=rank, world_size=world) if in_process else actor
    if eval_fn is None:  # the default evaluation's split is checked before any work
        builders.check_split(config.scenes, config.eval_split, field="eval_split")
        eval_fn = evaluate_on_split
    loss_module = builders.build_loss(config, actor, reference_actor=reference_actor)
    loss_fn: Callable[[TensorDictBase], TensorDictBase] = loss_module
    if world > 1:
        ddp = nn.parallel.DistributedDataParallel(_LossTerms(loss_module), find_unused_parameters=True,
                                                  forward_sync_buffers=False)

        def loss_fn(rows: TensorDictBase) -> TensorDictBase:
            return TensorDict(ddp(rows), batch_size=[])
    advantage_module = builders.build_advantage(config)
    optimizer = builders.build_optimizer(config, model)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    logger = builders.build_logger(config) if main else None
    probe = None
    if config.probe_every and main:
        probe_seed = distributed.split_seed(config.seed, PROBE_STREAM)
        probe = builders.build_probe(config, env, device, seed=probe_seed)

    # ---- 2. resume
    start_step, history, evals, probes = 0, [], {}, {}
    ckpt_path = config.checkpoint_path
    resume_payload = None
    if distributed.broadcast_object(config.resume and ckpt_path.exists()):  # rank 0's view decides
        resume_payload = read_training_state(ckpt_path)
        check_resumable(config, resume_payload["config"], ckpt_path)
        start_step = int(resume_payload["position"]["step"])
    collector = builders.build_collector(local, env, policy, num_steps=max(config.steps - start_step, 1))
    try:
        if resume_payload is not None:  # after the collector is built: its first reset must not move the RNGs
            payload = load_training_state(ckpt_path, model=model, optimizer=optimizer, normalizer=normalizer)
            history = list(payload["position"].get("history", []))
            evals = dict(payload["position"].get("evals", {}))
            probes = dict(payload["position"].get("probes", {}))
        skipped_batches = int(history[-1].get("train/skipped_batches", 0)) if history else 0

        def checkpoint(step: int) -> Path:
            if main:  # atomic write by rank 0; the others wait so that nobody runs ahead of a checkpoint
                position = {"step": step, "frames": step * config.batch_size, "history": history,
                            "evals": evals, "probes": probes}
                save_training_state(ckpt_path, model=model, optimizer=optimizer, normalizer=normalizer,
                                    position=position, config=stored_config(config))
            distributed.barrier()
            return ckpt_path

        def evaluate() -> dict[str, Any]:
            result = eval_fn(actor, config) if main else None
            model.train()
            return distributed.broadcast_object(result)

        def run_probe(step: int) -> dict[str, float]:
            result = probe(actor) if probe is not None else None
            model.train()
            probes[str(step)] = distributed.broadcast_object(result)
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
                        disable=not (config.progress and main), dynamic_ncols=True)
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
            timer.reset()
            t0 = time.perf_counter()
            batch = next(iterator)
            collect_s = time.perf_counter() - t0
            sample_s = timer.seconds
            local_rows = batch.reshape(-1)  # [n, 1] -> [n]
            _check_groups(local_rows, config.group_size)

            # the reference log-probs once for all epochs (on this rank's rows), then every rank's rows
            t1 = time.perf_counter()
            analytic = config.kl_coef > 0 and config.kl_estimator == "analytic"
            if analytic or config.hold_coef > 0:
                local_rows.set(schema.REF_PARAMS_KEY, loss_module.reference_params(local_rows))
            if config.kl_coef > 0 and not analytic:
                local_rows.set(schema.REF_ACTION_LOG_PROB_KEY, loss_module.reference_log_prob(local_rows))
            tc = time.perf_counter()
            rows = distributed.all_gather_rows(local_rows) if world > 1 else local_rows  # [N]
            _sync_running_normalizer(normalizer, world)
            comm_s = time.perf_counter() - tc

            # NaN/inf anywhere in the batch: skip it (every rank decides alike: the rows are the same)
            found = guards.find_non_finite(rows)
            tc = time.perf_counter()
            bad_batch = distributed.any_rank(bool(found), device=device)
            comm_s += time.perf_counter() - tc
            outputs, grad_norms, skipped = [], [], 0
            if bad_batch:
                skipped_batches += 1
                if main and found:
                    message = guards.describe(found, step=step)
                    warnings.warn(f"{message}; the batch is skipped (no update) and counted in "
                                  "train/skipped_batches", guards.NonFiniteBatchWarning, stacklevel=2)
            else:
                rows = advantage_module(rows)  # group-relative, on the whole batch
                shuffle = torch.Generator().manual_seed(distributed.split_seed(seed, SHUFFLE_STREAM))
                outputs, grad_norms, skipped, update_comm_s = _update(
                    config, rows, loss_fn=loss_fn, optimizer=optimizer, params=params, shuffle=shuffle,
                    step=step, dist_info=dist_info, device=device)
                comm_s += update_comm_s
            collector.update_policy_weights_()
            update_s = time.perf_counter() - t1

            # log
            quality, bonus = env.reward_module.parts(rows.get(schema.REWARD_TERMS_KEY))
            scalars = {**reward_scalars(rows, quality=quality, bonus=bonus),
                       **exploration_scalars(rows, group_size=config.group_size),
                       **(loss_scalars(outputs, grad_norms) if outputs else {}),
                       "optim/learning_rate": float(optimizer.param_groups[0]["lr"]),
                       "optim/skipped_updates": float(skipped),
                       "train/skipped_batches": float(skipped_batches),
                       "perf/collect_s": collect_s, "perf/sample_s": sample_s,
                       "perf/env_s": max(collect_s - sample_s, 0.0), "perf/update_s": update_s,
                       "perf/comm_s": comm_s,
                       "perf/scenes_per_s": config.scenes_per_batch / max(collect_s + update_s, 1e-9)}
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
    if not stopped_early and main:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary

"""Build each part of a GRPO run from a `GRPOConfig`: model, reward, env, actor, loss, optimizer, logger.

One function per part, so that the loop in `explorevla_rl.training.grpo` reads top to bottom and a
script can swap one part (another reward term, another logger) without touching the others.

Example:
    >>> from explorevla_rl.training.builders import resolve_device
    >>> resolve_device("cpu")
    device(type='cpu')
"""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path
from typing import Any

import torch
from torch import nn

from explorevla_rl.training.config import GRPOConfig


def resolve_device(name: str | torch.device) -> torch.device:
    """``"auto"`` -> cuda when available, else cpu; anything else is checked against the machine."""
    if isinstance(name, torch.device):
        return name
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={name!r} but CUDA is not available on this machine; use --device cpu "
                         "or auto")
    return device


# --------------------------------------------------------------------------------------------------
# Model and policy
def build_model(config: GRPOConfig, device: torch.device) -> tuple[nn.Module, Any]:
    """The stage-1 unified model with fresh LoRA adapters, and its entropy normalizer.

    The normalizer comes from the stage-1 checkpoint when it stores calibrated bounds; otherwise a
    running-mode normalizer is made (its state is checkpointed with the run). ``config.min_log_std``
    raises the model's lower bound on the head's ``log_std`` (``model.config.log_std_min``), so the
    policy and its reference (the same model, adapters disabled) sample with that floor.
    """
    from explorevla_rl.policies import apply_lora
    from explorevla_rl.world_model.checkpoint import load_checkpoint
    from explorevla_rl.world_model.normalizer import EntropyNormalizer

    path = Path(config.stage1_checkpoint)
    if not path.exists():
        raise FileNotFoundError(f"stage1_checkpoint={str(path)!r} does not exist; train stage 1 first "
                                "(`explorevla-rl train-stage1 --scenes DIR --out CKPT`) or run "
                                "examples/grpo_navsim.py, which does both")
    model, normalizer = load_checkpoint(path, device=device)
    apply_lora(model, rank=config.lora_rank, alpha=config.lora_alpha,
               target_modules=list(config.lora_target_modules) if config.lora_target_modules else None,
               train_head=config.train_head)
    model.to(device)
    if config.min_log_std is not None:
        set_min_log_std(model, config.min_log_std)
    if normalizer is None:
        normalizer = EntropyNormalizer(mode="running")
    return model, normalizer


def set_min_log_std(model: nn.Module, min_log_std: float) -> None:
    """Raise (or lower) the model's floor on the trajectory head's ``log_std``, in place.

    The unified model (and the HF backbone) clamp ``log_std`` to ``[config.log_std_min,
    config.log_std_max]`` in ``plan``; this replaces ``log_std_min``.
    """
    model_config = getattr(model, "config", None)
    if model_config is None or not hasattr(model_config, "log_std_min"):
        raise TypeError(f"{type(model).__name__} has no config.log_std_min to set min_log_std on; use the "
                        "unified model (explorevla_rl.world_model.model.UnifiedModel) or min_log_std=None")
    if not min_log_std < model_config.log_std_max:
        raise ValueError(f"min_log_std={min_log_std} must be below the model's log_std_max="
                         f"{model_config.log_std_max}")
    model.config = dataclasses.replace(model_config, log_std_min=float(min_log_std))


def load_policy_model(checkpoint: str | Path, *, device: torch.device | str = "cpu") -> nn.Module:
    """A trained policy model from a GRPO checkpoint file, or a stage-1 checkpoint directory as it is.

    A GRPO checkpoint stores its config (which stage-1 checkpoint and which LoRA settings) and the
    trained adapter parameters; the stage-1 model is loaded, adapted the same way, and those are copied in.
    The run's ``min_log_std`` is not applied (see `build_model`).
    """
    from explorevla_rl.training.checkpoint import load_trainable_state_dict, read_training_state
    from explorevla_rl.world_model.checkpoint import load_checkpoint

    device = resolve_device(device)
    path = Path(checkpoint)
    if path.is_dir():  # a stage-1 checkpoint
        model, _ = load_checkpoint(path, device=device)
        return model.eval()
    payload = read_training_state(path)
    config = GRPOConfig.from_dict(payload["config"])
    # the sampling-std floor is a training-time exploration setting: the loaded policy samples (best-of-N)
    # from its head's own std, bounded as the stage-1 model was; its mean is the same either way
    model, _ = build_model(config.replace(min_log_std=None), device)
    load_trainable_state_dict(model, payload["trainable"], source=str(path))
    return model.eval()


def build_actor(model: nn.Module) -> nn.Module:
    """The trajectory policy (`explorevla_rl.policies.make_trajectory_actor`)."""
    from explorevla_rl.policies import make_trajectory_actor

    return make_trajectory_actor(model)


# --------------------------------------------------------------------------------------------------
# Reward and env
def build_reward(config: GRPOConfig, model: nn.Module, normalizer: Any) -> Any:
    """The reward of ``config.reward``.

    * ``"safety_gated"``: PDMS + lambda * bonus where PDMS > delta (the paper's eq. 7);
    * ``"pdms"``: PDMS alone (the baseline row of Table 5);
    * ``"bonus"``: the exploration bonus alone (PDMS still computed and logged, with weight 0).

    The bonus is the stage-1 world model's normalized token entropy: the same model with its LoRA
    adapters disabled.
    """
    from explorevla_rl.policies import adapters_disabled
    from explorevla_rl.rewards import ExplorationBonus, PDMReward, RewardModule, SafetyGatedReward

    quality = PDMReward(config.pdm_version)
    if config.reward == "pdms":
        return RewardModule([quality])
    bonus = ExplorationBonus(model, normalizer, context=lambda: adapters_disabled(model))
    if config.reward == "bonus":
        return RewardModule([bonus, quality], weights=[1.0, 0.0])
    return RewardModule([SafetyGatedReward(quality=quality, bonus=bonus, delta=config.safety_delta,
                                           weight=config.bonus_weight)])


def reward_parts(config: GRPOConfig, terms: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """The quality part Q and the bonus part B of each row's reward (R = Q + B), from the reward terms.

    Shapes:
        terms: TensorDict [N] of ``("next", "reward_terms")`` -> (Q [N], B [N])
    """
    score = "pdms" if config.pdm_version == "v1" else "epdms"
    quality = terms.get(score)
    if config.reward == "pdms":
        return quality, torch.zeros_like(quality)
    if config.reward == "bonus":
        bonus = terms.get("bonus")
        return torch.zeros_like(bonus), bonus
    return quality, terms.get("bonus_contribution")


def build_env(config: GRPOConfig, scenes: Any, reward: Any, device: torch.device,
              shard: tuple[int, int] = (0, 1)) -> Any:
    """`SceneReplayEnv` drawing ``scenes_per_batch`` scenes per reset, each repeated ``group_size`` times.

    ``scenes=None`` opens ``config.train_split`` of the dataset at ``config.scenes``. ``shard`` is
    ``(rank, world_size)`` of a distributed run: this rank draws only its slice of the scenes.
    """
    from explorevla_rl.envs import SceneReplayEnv

    if scenes is None:
        scenes, split = config.scenes, config.train_split
    else:
        split = None
    return SceneReplayEnv(scenes, reward=reward, num_scenes=config.scenes_per_batch,
                          group_size=config.group_size, sampling="random", seed=config.seed, device=device,
                          split=split, shard=tuple(shard))


def build_collector(config: GRPOConfig, env: Any, actor: nn.Module, *, num_steps: int) -> Any:
    """A TorchRL `Collector` yielding one collection (``batch_size`` rows, one env step) per iteration.

    ``reset_at_each_iter=True``: each iteration draws its scenes with a reset at its start, so that the
    draw depends only on the env's seed at that moment (which the loop sets per step, making resumed
    runs draw the same scenes), never on what the previous iteration's automatic reset left behind.
    """
    from torchrl.collectors import Collector

    return Collector(env, actor, frames_per_batch=config.batch_size,
                     total_frames=num_steps * config.batch_size,
                     reset_at_each_iter=True, auto_register_policy_transforms=False)


def seed_collection(env: Any, collector: Any, seed: int) -> None:
    """Seed the scene draw of the next collection, in this process or in every collector worker.

    In-process (``collector_workers=0``) this is ``env.set_seed(seed)``. With worker processes each
    worker's env and torch RNG are seeded from ``seed`` (worker i gets the i-th seed of the chain TorchRL's
    `MultiSyncCollector.set_seed` draws), so a fixed number of workers gives the same draw run to run.
    """
    from torchrl.collectors import Collector

    if collector is None or isinstance(collector, Collector):  # in-process: the loop's env collects
        env.set_seed(seed)
        return
    collector.set_seed(seed)


# --------------------------------------------------------------------------------------------------
# Loss and optimisation
def build_loss(config: GRPOConfig, actor: nn.Module) -> nn.Module:
    """`explorevla_rl.losses.GRPOLoss` with the config's clip range and KL settings."""
    from explorevla_rl.losses import GRPOLoss

    return GRPOLoss(actor, clip_epsilon=config.clip_epsilon, clip_epsilon_high=config.clip_epsilon_high,
                    kl_coef=config.kl_coef, kl_estimator=config.kl_estimator)


def build_advantage(config: GRPOConfig) -> nn.Module:
    """`explorevla_rl.losses.GroupRelativeAdvantage` with the config's scaling."""
    from explorevla_rl.losses import GroupRelativeAdvantage

    return GroupRelativeAdvantage(scale=config.advantage_scale)


def build_optimizer(config: GRPOConfig, model: nn.Module) -> torch.optim.Optimizer:
    """AdamW over the parameters that train (the LoRA adapters and, with ``train_head``, the head copy)."""
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("the model has no trainable parameters; apply LoRA (build_model does) before "
                         "building the optimizer")
    return torch.optim.AdamW(params, lr=config.learning_rate, weight_decay=config.weight_decay)


# --------------------------------------------------------------------------------------------------
# Logging
def build_logger(config: GRPOConfig) -> Any:
    """A TorchRL logger writing under ``out_dir/logs`` (``None`` for ``logger="none"``).

    CSV needs nothing; ``"tensorboard"`` needs the ``tensorboard`` package and ``"wandb"`` the ``wandb``
    package (``pip install 'explorevla-rl[tensorboard]'`` / ``[wandb]``).
    """
    log_dir = str(Path(config.out_dir) / "logs")
    if config.logger == "none":
        return None
    if config.logger == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name=config.exp_name, log_dir=log_dir)
    package = {"tensorboard": "tensorboard", "wandb": "wandb"}[config.logger]
    if importlib.util.find_spec(package) is None:
        raise ImportError(f"logger={config.logger!r} needs the {package!r} package: "
                          f"pip install 'explorevla-rl[{package}]', or use logger='csv'")
    if config.logger == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name=config.exp_name, log_dir=log_dir)
    from torchrl.record.loggers import WandbLogger

    return WandbLogger(exp_name=config.exp_name, save_dir=log_dir, project="explorevla-rl")

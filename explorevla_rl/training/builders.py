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
import functools
import importlib.util
import pickle
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchrl.collectors import Collector

from explorevla_rl import schema
from explorevla_rl.envs import SceneReplayEnv, Shard
from explorevla_rl.envs.source import SceneBatchSource
from explorevla_rl.losses import GroupRelativeAdvantage, GRPOLoss
from explorevla_rl.policies import ResidualPlanner, adapters_disabled, apply_lora, make_trajectory_actor
from explorevla_rl.policies.distribution import TrajectoryDistribution
from explorevla_rl.policies.lora import has_adapters
from explorevla_rl.rewards import (
    ExplorationBonus,
    PDMReward,
    RewardModule,
    SafetyGatedReward,
    load_reward_term,
)
from explorevla_rl.rewards.plugins import parse_term_spec
from explorevla_rl.scenes.dataset import SceneDataset, load_index
from explorevla_rl.seeds import offset_seed
from explorevla_rl.training.checkpoint import (
    RESIDUAL_STD_UNITS_SINCE,
    check_model_config,
    load_trainable_state_dict,
    read_training_state,
)
from explorevla_rl.training.config import GRPOConfig
from explorevla_rl.training.functional import scheduled_learning_rate
from explorevla_rl.training.probe import ProbeSet
from explorevla_rl.world_model.agent_perception import AgentPerception
from explorevla_rl.world_model.checkpoint import load_agent_perception, load_checkpoint, load_normalizers
from explorevla_rl.world_model.normalizer import EntropyNormalizer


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

    The normalizer is the stage-1 checkpoint's, of ``config.bonus_signal`` (`bonus_normalizer`), when it
    stores calibrated bounds; otherwise a running-mode normalizer is made (its state is checkpointed with
    the run). Settings that cannot fit the
    model fail here, before scenes, env or collector are built: LoRA targets that match no module, and
    (``resume=True``) a run checkpoint written for a model of another size (`check_checkpoint_fits`).
    ``config.min_log_std`` raises the model's lower bound on the head's ``log_std``
    (``model.config.log_std_min``), so the policy and its reference (the same model, adapters disabled)
    sample with that floor.
    """

    path = Path(config.stage1_checkpoint)
    if not path.exists():
        raise FileNotFoundError(f"stage1_checkpoint={str(path)!r} does not exist; train stage 1 first "
                                "(`explorevla-rl train-stage1 --scenes DIR --out CKPT`) or run "
                                "examples/grpo_navsim.py, which does both")
    model, normalizer = load_checkpoint(path, device=device)
    if needs_bonus(config):
        normalizer = bonus_normalizer(config)
        if config.resume and config.checkpoint_path.exists():
            check_bonus_signal_fits(config)
    if normalizer is None:
        normalizer = EntropyNormalizer(mode="running", signal=config.bonus_signal)
    if config.policy == "residual":  # the stage-1 planner frozen, a small head trains
        perception = None
        if config.perception_checkpoint is not None:
            if not Path(config.perception_checkpoint).exists():
                raise FileNotFoundError(f"perception_checkpoint={config.perception_checkpoint!r} does not "
                                        "exist; train one (`explorevla-rl train-perception --scenes DIR "
                                        "--out DIR`) or set perception_checkpoint=None")
            perception = load_agent_perception(config.perception_checkpoint, device=device)
        residual = ResidualPlanner(model, config.noise_model(), reads_plan=config.residual_reads_plan,
                                   perception=perception).to(device)
        if config.resume and config.checkpoint_path.exists():
            check_checkpoint_fits(config.checkpoint_path, residual)
        return residual, normalizer
    targets = list(config.lora_target_modules) if config.lora_target_modules else None
    try:
        apply_lora(model, rank=config.lora_rank, alpha=config.lora_alpha, target_modules=targets,
                   train_head=config.train_head)
    except ValueError as err:
        raise ValueError(f"lora_target_modules={config.lora_target_modules!r}: {err}; set "
                         "lora_target_modules (--lora-target-modules) to names from that list, or leave it "
                         "unset for the model's default targets") from err
    if config.resume and config.checkpoint_path.exists():
        check_checkpoint_fits(config.checkpoint_path, model)
    model.to(device)
    if config.min_log_std is not None:
        set_min_log_std(model, config.min_log_std)
    return model, normalizer


def check_checkpoint_fits(path: str | Path, model: nn.Module) -> None:
    """Refuse a GRPO checkpoint written for another model (size, policy, LoRA settings), naming what differs.

    The stored model config is compared field by field (``dim 16 vs 32``), then what trains (``policy``),
    then the trainable parameters' names and shapes (which also catches other LoRA settings).
    """

    payload = read_training_state(path)
    check_model_config(payload, model, source=f"checkpoint {path}")
    check_residual_units(payload, path)
    stored_policy = payload.get("config", {}).get("policy", "lora")  # older checkpoints: LoRA
    policy = "residual" if isinstance(model, ResidualPlanner) else "lora"
    if stored_policy != policy:
        raise ValueError(f"checkpoint {path} was trained with policy={stored_policy!r}, this run builds "
                         f"policy={policy!r}; resume with --policy {stored_policy} or start a new out_dir")
    if isinstance(model, ResidualPlanner):
        stored_reads = bool(payload.get("config", {}).get("residual_reads_plan", False))  # older: False
        if stored_reads != model.reads_plan:
            raise ValueError(f"checkpoint {path} was trained with residual_reads_plan={stored_reads}, this "
                             f"run builds residual_reads_plan={model.reads_plan}; resume with the same "
                             "setting (--residual-reads-plan) or start a new out_dir")
        stored_perception = payload.get("config", {}).get("perception_checkpoint")  # older: None
        if (stored_perception is None) != (model.perception is None):
            built = "with" if model.perception is not None else "without"
            raise ValueError(f"checkpoint {path} was trained with perception_checkpoint="
                             f"{stored_perception!r}, this run builds a head {built} agent perception; "
                             "resume with the same setting (--perception-checkpoint) or start a new out_dir")
        stored_noise = GRPOConfig.from_dict(payload["config"]).noise_model()  # the head's coefficients
        if repr(stored_noise) != repr(model.noise):
            raise ValueError(f"checkpoint {path} was trained with the noise model {stored_noise!r}, this "
                             f"run builds {model.noise!r}; the residual head outputs that model's "
                             "coefficients, so resume with the same noise and noise_settings (--noise, "
                             "--noise-settings) or start a new out_dir")
    params = dict(model.named_parameters())
    trainable = sorted(n for n, p in params.items() if p.requires_grad)
    stored = payload["trainable"]
    missing = [n for n in trainable if n not in stored]
    unknown = sorted(n for n in stored if n not in params or not params[n].requires_grad)
    reshaped = [f"{n} {tuple(stored[n].shape)} vs {tuple(params[n].shape)}" for n in trainable
                if n in stored and tuple(stored[n].shape) != tuple(params[n].shape)]
    if missing or unknown or reshaped:
        raise ValueError(f"checkpoint {path} does not fit this model: missing {missing[:3]}, unknown "
                         f"{unknown[:3]}, other shapes (checkpoint vs model) {reshaped[:3]}; resume with "
                         "the stage-1 checkpoint and LoRA settings (lora_rank, lora_target_modules, "
                         "train_head) it was trained with, or start a new out_dir")


def check_bonus_signal_fits(config: GRPOConfig) -> None:
    """Refuse to resume a run whose checkpoint was trained with another ``bonus_signal``.

    The run checkpoint restores the bonus's normalizer, calibrated on the signal the run started with;
    read with another signal, its bounds would map the new signal to other bonuses without a word.
    """
    stored = read_training_state(config.checkpoint_path).get("config", {}).get("bonus_signal", "entropy")
    if stored != config.bonus_signal:
        raise ValueError(f"checkpoint {config.checkpoint_path} was trained with bonus_signal={stored!r}, "
                         f"this run asks for bonus_signal={config.bonus_signal!r}; resume with "
                         f"--bonus-signal {stored} or start a new out_dir")


def check_residual_units(payload: dict[str, Any], path: str | Path) -> None:
    """Refuse a residual-policy checkpoint whose head output raw coefficients (format version 1).

    Since format version `RESIDUAL_STD_UNITS_SINCE` the residual head's outputs are multiplied by the
    noise model's stds; an older head loaded as it is would plan other trajectories without a word.
    """
    policy = payload.get("config", {}).get("policy", "lora")
    version = payload.get("format_version", 0)
    if policy == "residual" and version < RESIDUAL_STD_UNITS_SINCE:
        raise ValueError(f"checkpoint {path} (format version {version}) holds a residual head that outputs "
                         "raw noise coefficients; this library's head outputs them in units of the noise "
                         "model's stds, so the stored head would plan other trajectories. Retrain it "
                         "(explorevla-rl grpo --policy residual ...) or use the library version that "
                         "wrote it")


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

    device = resolve_device(device)
    path = Path(checkpoint)
    if path.is_dir():  # a stage-1 checkpoint
        model, _ = load_checkpoint(path, device=device)
        return model.eval()
    payload = read_training_state(path)
    check_residual_units(payload, path)
    config = GRPOConfig.from_dict(payload["config"])
    # the sampling-std floor is a training-time exploration setting: the loaded policy samples (best-of-N)
    # from its head's own std, bounded as the stage-1 model was; its mean is the same either way
    model, _ = build_model(config.replace(min_log_std=None, resume=False), device)
    check_model_config(payload, model, source=f"GRPO checkpoint {path} (stage1_checkpoint "
                                              f"{config.stage1_checkpoint!r})")
    load_trainable_state_dict(model, payload["trainable"], source=str(path))
    return model.eval()


def build_actor(model: nn.Module, config: GRPOConfig | None = None) -> nn.Module:
    """The trajectory policy (`explorevla_rl.policies.make_trajectory_actor`) exploring with the config's
    noise model (``config=None``: the per-pose Gaussian of the head)."""

    return make_trajectory_actor(model, noise=None if config is None else config.noise_model())


def build_reference(model: nn.Module, config: GRPOConfig) -> nn.Module | None:
    """The KL reference of `build_model`'s policy: None for LoRA (the loss disables the adapters), the
    frozen stage-1 planner for ``policy="residual"`` (what the residual planner is at its start)."""

    if not isinstance(model, ResidualPlanner):
        return None
    return build_actor(model.planner, config).requires_grad_(False)


def world_model_of(model: nn.Module) -> nn.Module:
    """The stage-1 unified model inside `build_model`'s policy (the exploration bonus reads it)."""
    return model.planner if isinstance(model, ResidualPlanner) else model


# --------------------------------------------------------------------------------------------------
# Reward and env
#: names that stand for the run's own terms: the PDM score of ``config.pdm_version``, and the exploration
#: bonus of the stage-1 world model (which needs the model, so it is built here, not by `load_reward_term`)
PDM_NAMES = ("pdm", "pdms")
BONUS_NAMES = ("exploration_bonus", "bonus", "safety_gated")


def reward_term_names(config: GRPOConfig) -> list[str]:
    """The names of every term of the configured reward (``config.reward``, then ``reward_terms``)."""

    names = [] if config.reward is None else [config.reward]
    return names + [parse_term_spec(spec)[0] for spec in config.reward_terms]


def describe_reward(config: GRPOConfig) -> str:
    """``reward='safety_gated'`` (and ``reward_terms=(...)`` when there are some), as errors name it."""
    text = f"reward={config.reward!r}"
    return text + f" + reward_terms={config.reward_terms!r}" if config.reward_terms else text


def needs_bonus(config: GRPOConfig) -> bool:
    """Whether the configured reward holds the world-model exploration bonus."""
    return any(name in BONUS_NAMES for name in reward_term_names(config))


def build_reward(config: GRPOConfig, model: nn.Module, normalizer: Any) -> Any:
    """The reward of ``config.reward`` plus ``config.reward_terms`` (a `RewardModule`).

    ``config.reward`` is a recipe of the paper's Table 5 or any one term:

    * ``"safety_gated"``: PDMS + lambda * bonus where PDMS > delta (the paper's eq. 7);
    * ``"pdms"`` (or ``"pdm"``): PDMS alone (the baseline row of Table 5);
    * ``"bonus"``: the exploration bonus alone (PDMS still computed and logged, with weight 0);
    * ``"exploration_bonus"``: the bonus alone; any other name: `load_reward_term` (a plug-in's entry
      point or an import path), built with no arguments.

    Each ``reward_terms`` item ``"NAME[:WEIGHT]"`` adds that term with that weight. The bonus is the
    stage-1 world model's normalized token entropy: the same model with its LoRA adapters disabled.
    """

    bonus = None
    if needs_bonus(config):  # the stage-1 world model: adapters off, or the residual's frozen planner
        world = world_model_of(model)
        context = (lambda: adapters_disabled(world)) if has_adapters(world) else None
        bonus = ExplorationBonus(world, normalizer, context=context, signal=config.bonus_signal)
    return _from_config(_combine_reward(config, bonus))


def bonus_normalizer(config: GRPOConfig) -> EntropyNormalizer | None:
    """The stage-1 checkpoint's normalizer of ``config.bonus_signal`` (None: the checkpoint stores none).

    Stage 1 calibrates one per signal (`training.stage1.calibrate_normalizer`); a checkpoint that holds
    normalizers but not this signal's is refused, since bounds calibrated on one signal misread another.
    """
    normalizers = load_normalizers(config.stage1_checkpoint)
    if not normalizers:
        return None
    if config.bonus_signal not in normalizers:
        raise ValueError(f"bonus_signal={config.bonus_signal!r}: the stage-1 checkpoint "
                         f"{config.stage1_checkpoint!r} holds normalizers of {sorted(normalizers)} only; "
                         "retrain stage 1 (`explorevla-rl train-stage1` calibrates one for each signal) or "
                         "set bonus_signal (--bonus-signal) to one of those")
    return normalizers[config.bonus_signal]


def build_worker_reward(config: GRPOConfig, device: torch.device | str = "cpu") -> Any:
    """The configured reward where no stage-1 policy is at hand: a collector worker, or a run whose policy
    is the caller's own (``train_grpo(actor=...)``); the bonus's world model is loaded from the checkpoint.

    The bonus needs only the frozen stage-1 world model (the policy with its adapters off is that model),
    so it is built from ``config.stage1_checkpoint`` with no adapters and no link to the learner.
    The normalizer must be the checkpoint's calibrated (fixed) one: a running normalizer would move
    apart in every worker and is refused by `check_collector_workers`.
    """
    return _from_config(_combine_reward(config, frozen_stage1_bonus(config, device) if needs_bonus(config)
                                        else None))


def frozen_stage1_bonus(config: GRPOConfig, device: torch.device | str = "cpu") -> Any:
    """The exploration bonus of the frozen stage-1 world model at ``config.stage1_checkpoint``.

    Its entropy normalizer must be calibrated (fixed): stage 1 calibrates it (`train-stage1`).
    """

    if not Path(config.stage1_checkpoint).exists():
        raise FileNotFoundError(f"{describe_reward(config)} holds the exploration bonus, which "
                                "needs the stage-1 world model, but "
                                f"stage1_checkpoint={config.stage1_checkpoint!r} "
                                "does not exist; train stage 1 (`explorevla-rl train-stage1`) or choose a "
                                "reward without the bonus (e.g. reward='pdms')")
    model, _ = load_checkpoint(config.stage1_checkpoint, device=device)
    model.requires_grad_(False)
    normalizer = bonus_normalizer(config)
    if normalizer is None or normalizer.mode != "fixed" or not normalizer.calibrated:
        if config.collector_workers:
            raise ValueError(_running_normalizer_message(config))
        raise ValueError(f"{describe_reward(config)}: the exploration bonus of the frozen stage-1 "
                         f"world model needs a calibrated (fixed) entropy normalizer, and the checkpoint "
                         f"{config.stage1_checkpoint!r} holds none; calibrate it in stage 1 (`explorevla-rl "
                         "train-stage1` does), pass reward= yourself, or choose a reward without the bonus")
    normalizer.training = False
    return ExplorationBonus(model, normalizer, signal=config.bonus_signal)


def _combine_reward(config: GRPOConfig, bonus: Any) -> Any:

    terms: list[Any] = []
    weights: list[float] = []
    if config.reward == "bonus":  # Table 5's bonus-only row: PDMS is still scored and logged
        terms, weights = [bonus, _term(config, "pdms", bonus)], [1.0, 0.0]
    elif config.reward is not None:
        terms, weights = [_term(config, config.reward, bonus)], [1.0]
    for spec in config.reward_terms:
        name, weight = parse_term_spec(spec)
        terms.append(_term(config, name, bonus))
        weights.append(weight)
    return RewardModule(terms, weights=weights)


def _term(config: GRPOConfig, name: str, bonus: Any) -> Any:
    """One term by name: the run's PDM score, bonus or gated reward, else `load_reward_term(name)`."""

    if name in PDM_NAMES:
        return PDMReward(config.pdm_version)
    if name == "safety_gated":
        return SafetyGatedReward(quality=PDMReward(config.pdm_version), bonus=bonus,
                                 delta=config.safety_delta, weight=config.bonus_weight)
    if name in BONUS_NAMES:
        return bonus
    return load_reward_term(name)


def _running_normalizer_message(config: GRPOConfig) -> str:
    return (f"collector_workers={config.collector_workers} with {describe_reward(config)}: the "
            f"stage-1 checkpoint {config.stage1_checkpoint!r} holds no calibrated (fixed) entropy "
            "normalizer, and a running one would drift apart in each worker process; calibrate it in stage 1 "
            "(`explorevla-rl train-stage1` does, see training.stage1.calibrate_normalizer), or set "
            "collector_workers=0, or reward='pdms'")


#: set on the reward modules that `build_reward` / `build_worker_reward` make: collector workers rebuild
#: those from the config instead of receiving the module (whose world model would be pickled along)
FROM_CONFIG_ATTR = "built_from_config"


def _from_config(reward: Any) -> Any:
    setattr(reward, FROM_CONFIG_ATTR, True)
    return reward


def _built_from_config(reward: Any) -> bool:
    return bool(getattr(reward, FROM_CONFIG_ATTR, False))


def build_env(config: GRPOConfig, scenes: Any, reward: Any, device: torch.device,
              shard: tuple[int, int] = (0, 1)) -> Any:
    """`SceneReplayEnv` drawing ``scenes_per_batch`` scenes per reset, each repeated ``group_size`` times.

    ``scenes=None`` opens ``config.train_split`` of the dataset at ``config.scenes``. ``shard`` is
    ``(rank, world_size)`` of a distributed run: this rank draws only its slice of the scenes.
    """

    if scenes is None:
        scenes, split = config.scenes, config.train_split
        check_split(config.scenes, config.train_split, field="train_split")
    else:
        split = None
    return SceneReplayEnv(scenes, reward=reward, num_scenes=config.scenes_per_batch,
                          group_size=config.group_size, sampling="random", seed=config.seed, device=device,
                          split=split, shard=tuple(shard))


def check_split(scenes: str | Path, split: str, *, field: str) -> None:
    """Refuse a split the dataset at ``scenes`` does not have, naming the config field and the splits it has.

    A path that is no dataset is left to `SceneReplayEnv` (whose errors say how to make one).
    """

    if not (Path(scenes) / "index.json").is_file():
        return
    available = sorted({entry["split"] for entry in load_index(scenes)["scenes"]})
    if split not in available:
        raise ValueError(f"{field}={split!r}: the scene dataset at {str(scenes)!r} has no such split, only "
                         f"{available}; set {field} (--{field.replace('_', '-')}) to one of them")


def build_collector(config: GRPOConfig, env: Any, actor: nn.Module, *, num_steps: int) -> Any:
    """A TorchRL collector yielding one collection (``batch_size`` rows, one env step) per iteration.

    ``collector_workers=0``: a `Collector` stepping ``env`` in this process. ``collector_workers=N``:
    ``Collector(..., num_collectors=N, sync=True)``, i.e. a `MultiSyncCollector` (or a `RayCollector`
    with ``collector_backend="ray"``) whose N workers each build their own env over shard
    ``(rank, world_size, worker, N)`` of ``env``'s scenes and their own reward (`make_worker_env`), draw
    ``scenes_per_batch / N`` scenes each, sample with the shared policy and score there; the batch
    stacks the workers' rows ``[N, batch_size / N, 1]``, so ``reshape(-1)`` still holds whole adjacent
    groups. Call ``update_policy_weights_()`` after each update and ``shutdown()`` at the end.

    ``reset_at_each_iter=True``: each iteration draws its scenes with a reset at its start, so that the
    draw depends only on the env's seed at that moment (which the loop sets per step through
    `seed_collection`, making resumed runs draw the same scenes), never on what the previous iteration's
    automatic reset left behind.
    """

    check_model_fits_scenes(actor, env)
    common = dict(frames_per_batch=config.batch_size, total_frames=num_steps * config.batch_size,
                  reset_at_each_iter=True)
    if config.collector_workers == 0:
        return Collector(env, actor, auto_register_policy_transforms=False, **common)
    env_fns = worker_env_factories(config, env)
    if config.collector_backend == "ray":
        if importlib.util.find_spec("ray") is None:
            raise ImportError("collector_backend='ray' needs the 'ray' package: pip install ray (or use "
                              "collector_backend='process' for local worker processes)")
        return Collector(env_fns, actor, backend="ray", num_collectors=len(env_fns), sync=True,
                         backend_options={"collector_kwargs": {"auto_register_policy_transforms": False},
                                          "remote_configs": {"num_cpus": 1}}, **common)
    return Collector(env_fns, actor, num_collectors=len(env_fns), sync=True, cat_results="stack",
                     auto_register_policy_transforms=False, **common)


def check_model_fits_scenes(policy: nn.Module, env: Any) -> None:
    """Refuse scenes whose camera frames the policy's model cannot read (another image size, or fewer frames
    than the model reads: it reads the latest ``num_frames``, so scenes may hold more).

    Looks for the unified model inside ``policy`` (a module with ``config.tokenizer.image_hw``) and for an
    agent perception (`AgentPerception`, which reads the latest ``config.frames``); other models are left
    to their own shape checks.
    """
    frames, _, height, width = env.observation_spec[schema.IMAGE_KEY].shape[-4:]
    perception = next((m for m in policy.modules() if isinstance(m, AgentPerception)), None)
    if perception is not None and frames < perception.config.frames:
        raise ValueError(f"the scenes hold {frames} camera frames each, the agent perception reads the "
                         f"latest {perception.config.frames}: generate the scenes with --past-frames "
                         f"{perception.config.frames - 1} (`scenes generate`), or train the perception on "
                         f"scenes of this history (`train-perception --frames {frames}`)")
    model_config = next((m.config for m in policy.modules()
                         if hasattr(getattr(m, "config", None), "tokenizer")), None)
    if model_config is None:
        return
    want_h, want_w = model_config.tokenizer.image_hw
    if (height, width) != (want_h, want_w) or frames < model_config.num_frames:
        raise ValueError(f"the scenes' camera frames are {frames} x {height}x{width} but the stage-1 model "
                         f"reads the latest {model_config.num_frames} of {want_h}x{want_w} (num_frames x "
                         "tokenizer.image_hw); use a stage-1 checkpoint trained on scenes of this size, or "
                         f"generate the scenes with image_hw=({want_h}, {want_w}) and at least "
                         f"{model_config.num_frames - 1} past frames")


def worker_env_factories(config: GRPOConfig, env: Any) -> list[functools.partial]:
    """One picklable env constructor per collector worker (`make_worker_env` with that worker's shard).

    The workers read the scenes ``env`` reads (a dataset reopened by path and split, or the in-memory
    `Scene` batch pickled along) and use ``env``'s reward: rebuilt from the config in each worker when
    `build_reward` made it (`build_worker_reward`), else pickled along (it must pickle: module-level
    functions and classes, no lambdas). Errors here, before any process starts, name what to change.
    """
    workers = config.collector_workers
    check_collector_workers(config, env)
    shard = env.sampler.shard
    reward = None if _built_from_config(env.reward_module) else env.reward_module
    scenes, split = _worker_scenes(env.source)
    for what, value in (("reward", reward), ("scenes", scenes)):
        if value is None:
            continue
        try:
            pickle.dumps(value)
        except (pickle.PicklingError, TypeError, AttributeError) as err:
            raise TypeError(f"collector_workers={workers}: the env's {what} ({type(value).__name__}) cannot "
                            f"be sent to worker processes ({err}); use module-level functions or classes "
                            "(no lambdas or local functions), or collector_workers=0") from err
    device = None if env.device is None else str(env.device)
    values = config.to_dict()
    return [functools.partial(make_worker_env, values, rank=shard.rank, world_size=shard.world_size,
                              worker=worker, device=device, scenes=scenes, split=split, reward=reward)
            for worker in range(workers)]


def check_collector_workers(config: GRPOConfig, env: Any) -> None:
    """Refuse worker settings that cannot work, before any process starts (errors name the value)."""
    workers = config.collector_workers
    shard = env.sampler.shard
    num_scenes, shards = len(env.source), shard.world_size * workers
    if num_scenes < shards:
        most = max(num_scenes // shard.world_size, 1)
        raise ValueError(f"collector_workers={workers} x world_size={shard.world_size} = {shards} scene "
                         f"shards, but the training scenes hold only {num_scenes}: every worker needs scenes "
                         f"of its own; set collector_workers <= {most} or add scenes")
    if _built_from_config(env.reward_module):
        for bonus in bonus_terms(env.reward_module):
            if bonus.normalizer.mode != "fixed" or not bonus.normalizer.calibrated:
                raise ValueError(_running_normalizer_message(config))


def bonus_terms(reward: Any) -> list[ExplorationBonus]:
    """The exploration bonuses of a `RewardModule`: its terms that are one, and the bonus of a gated term."""
    return [part for term in reward.terms for part in (term, getattr(term, "bonus", None))
            if isinstance(part, ExplorationBonus)]


def _worker_scenes(source: Any) -> tuple[Any, str | None]:
    """``(scenes, split)`` a worker opens: a dataset path and split (reopened), a Scene batch, a source."""

    if isinstance(source, SceneDataset):
        return str(source.path), source.split
    if isinstance(source, SceneBatchSource):
        return source.scenes, None
    return source, None


def make_worker_env(config_values: dict[str, Any], *, rank: int, world_size: int, worker: int,
                    device: str | None, scenes: Any = None, split: str | None = None,
                    reward: Any = None) -> Any:
    """A collector worker's `SceneReplayEnv`: shard ``(rank, world_size, worker, collector_workers)``,
    ``scenes_per_batch / collector_workers`` scenes per reset, the config's reward unless one is given.

    Module-level and fed plain values, so that TorchRL can pickle it into a spawned worker process.
    """

    config = GRPOConfig.from_dict(config_values)
    workers = config.collector_workers
    if reward is None:
        reward = build_worker_reward(config, device or "cpu")
    if scenes is None:
        scenes, split = config.scenes, config.train_split
    return SceneReplayEnv(scenes, reward=reward, num_scenes=config.scenes_per_batch // workers,
                          group_size=config.group_size, sampling="random",
                          seed=offset_seed(config.seed, rank * workers + worker), device=device, split=split,
                          shard=Shard(rank, world_size, worker, workers))


def seed_collection(env: Any, collector: Any, seed: int) -> None:
    """Seed the scene draw of the next collection, in this process or in every collector worker.

    In-process (``collector_workers=0``) this is ``env.set_seed(seed)``. With worker processes each
    worker's env and torch RNG are seeded from ``seed`` (worker i gets the i-th seed of the chain TorchRL's
    `MultiSyncCollector.set_seed` draws), so a fixed number of workers gives the same draw run to run.
    """

    if collector is None or isinstance(collector, Collector):  # in-process: the loop's env collects
        env.set_seed(seed)
        return
    collector.set_seed(seed)


def build_probe(config: GRPOConfig, env: Any, device: torch.device, *, seed: int) -> Any:
    """The run's `ProbeSet`: the first ``probe_scenes`` training scenes, G samples each, the env's reward,
    noise seeded with ``seed``."""

    count = min(config.probe_scenes, len(env.source))
    scenes = env.source.batch(list(range(count)))
    return ProbeSet(scenes, env.reward_module, group_size=config.group_size, seed=seed, device=device)


# --------------------------------------------------------------------------------------------------
# Loss and optimisation
def build_loss(config: GRPOConfig, actor: nn.Module, *,
               reference_actor: nn.Module | None = None) -> nn.Module:
    """`explorevla_rl.losses.GRPOLoss` with the config's clip range and anchors (KL, hold, behaviour cloning).

    The reference is ``reference_actor`` when given, else the actor with its LoRA adapters disabled. The
    behaviour-cloning error is scaled per coordinate by the model's ``pose_scale`` (as stage 1's L1).
    """

    model_config = next((m.config for m in actor.modules()
                         if hasattr(getattr(m, "config", None), "pose_scale")), None)
    bc_scale = None if model_config is None else torch.tensor(model_config.pose_scale, dtype=torch.float32)
    return GRPOLoss(actor, clip_epsilon=config.clip_epsilon, clip_epsilon_high=config.clip_epsilon_high,
                    kl_coef=config.kl_coef, kl_estimator=config.kl_estimator, hold_coef=config.hold_coef,
                    bc_coef=config.bc_coef, bc_scale=bc_scale,
                    reference_actor=reference_actor)


def check_own_actor(config: GRPOConfig, actor: nn.Module | None, reference_actor: nn.Module | None) -> None:
    """Refuse a caller's policy that the loop cannot train, before any work, saying what to change."""

    if actor is None:
        raise ValueError("reference_actor= was given without actor=: the built-in policy's reference is the "
                         "stage-1 model with its adapters disabled; pass actor= too, or drop reference_actor")
    for what, module in (("actor", actor), ("reference_actor", reference_actor)):
        if module is not None and not callable(getattr(module, "get_dist", None)):
            raise TypeError(f"{what} must be a TorchRL ProbabilisticActor (with get_dist), got "
                            f"{type(module).__name__}; see docs/custom_policy.md")
    if not any(p.requires_grad for p in actor.parameters()):
        raise ValueError("actor= has no parameter that requires grad: nothing would train")
    if config.min_log_std is not None:
        raise ValueError(f"min_log_std={config.min_log_std} floors the built-in model's std; with your own "
                         "actor= set min_log_std=None (small_cpu sets -2.0 with noise='per_pose') and bound "
                         "the std in the actor itself")
    if config.hold_coef > 0 and not _samples_trajectory_noise(actor):
        raise ValueError(f"hold_coef={config.hold_coef} holds the mean in the directions a trajectory noise "
                         "model does not explore, and the actor's distribution is not a "
                         "TrajectoryDistribution; set hold_coef=0, or build the actor with "
                         "explorevla_rl.policies.make_trajectory_actor")
    if config.kl_coef > 0 and reference_actor is None and not has_adapters(actor):
        raise ValueError(f"kl_coef={config.kl_coef} needs a reference policy: actor= has no LoRA adapters to "
                         "disable, so pass reference_actor= (e.g. copy.deepcopy(actor).requires_grad_(False) "
                         "before training) or set kl_coef=0")


def _samples_trajectory_noise(actor: nn.Module) -> bool:
    """Whether ``actor``'s distribution (TorchRL's ``distribution_class``) is a `TrajectoryDistribution`."""

    classes = [getattr(m, "distribution_class", None) for m in actor.modules()]
    return any(isinstance(c, type) and issubclass(c, TrajectoryDistribution) for c in classes)


def build_advantage(config: GRPOConfig) -> nn.Module:
    """`explorevla_rl.losses.GroupRelativeAdvantage` with the config's scaling."""

    return GroupRelativeAdvantage(scale=config.advantage_scale)


def build_optimizer(config: GRPOConfig, model: nn.Module) -> torch.optim.Optimizer:
    """AdamW over the parameters that train (the LoRA adapters and, with ``train_head``, the head copy)."""
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("the model has no trainable parameters; apply LoRA (build_model does) before "
                         "building the optimizer")
    return torch.optim.AdamW(params, lr=config.learning_rate, weight_decay=config.weight_decay)


def apply_lr_schedule(config: GRPOConfig, optimizer: torch.optim.Optimizer, step: int) -> None:
    """Set every parameter group's rate to the config's schedule at ``step`` (1-based; both GRPO loops
    call it before a step's updates; `explorevla_rl.training.functional.scheduled_learning_rate`)."""
    lr = scheduled_learning_rate(config.lr_schedule, config.learning_rate, step, config.steps)
    for group in optimizer.param_groups:
        group["lr"] = lr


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

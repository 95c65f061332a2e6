"""The GRPO run's configuration: one validated dataclass and two presets.

Numbers from the paper come from `explorevla_rl.defaults`; everything else (batch sizes, how often to
evaluate) is a run setting. `paper` keeps the paper's values; `small_cpu` is the preset the main job uses
on a 2-core CPU with the synthetic world (smaller batches and LoRA rank, because the model is tiny and
the run is a few dozen steps).

Example:
    >>> from explorevla_rl.training.config import GRPOConfig, paper, small_cpu
    >>> paper().group_size, paper().learning_rate, paper().safety_delta
    (8, 3e-06, 0.9)
    >>> small_cpu(steps=3).steps
    3
    >>> GRPOConfig(group_size=6, batch_size=32)
    Traceback (most recent call last):
    ...
    ValueError: batch_size=32 is not a multiple of group_size=6: each collection holds whole groups...
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from explorevla_rl import defaults
from explorevla_rl.choices import (
    ADVANTAGE_SCALES,
    BONUS_SIGNALS,
    KL_ESTIMATORS,
    LR_SCHEDULES,
    NOISE_MODELS,
    NOISE_SETTINGS,
    POLICIES,
)
from explorevla_rl.rewards.plugins import check_reward_name, parse_term_spec
from explorevla_rl.validation import check_clip_epsilon, check_number

#: the reward recipes of the paper's Table 5 (`training.builders.build_reward`); any term name works too
REWARDS = ("safety_gated", "pdms", "bonus")
PDM_VERSIONS = ("v1", "v2")
LOGGERS = ("csv", "tensorboard", "wandb", "none")
COLLECTOR_BACKENDS = ("process", "ray")
ENVS = ("scene_replay", "closed_loop")


@dataclass
class GRPOConfig:
    """Every setting of a GRPO run (stage 2), checked when built.

    Rows are trajectories: one collection holds ``batch_size`` rows, i.e. ``batch_size // group_size``
    scenes with ``group_size`` sampled trajectories each. Minibatches hold whole groups.

    Example:
        >>> config = GRPOConfig(group_size=4, batch_size=24, minibatch_size=8)
        >>> config.scenes_per_batch, GRPOConfig.from_dict(config.to_dict()) == config
        (6, True)
        >>> config.replace(collector_workers=4)
        Traceback (most recent call last):
        ...
        ValueError: collector_workers=4 does not divide the 6 scenes ... to one of [1, 2, 3, 6] or change ...
    """

    # ---- data and inputs
    scenes: str = "runs/grpo_navsim/scenes"  #: dataset directory (`SceneDataset`)
    stage1_checkpoint: str = "runs/grpo_navsim/stage1"  #: `world_model.load_checkpoint` path
    out_dir: str = "runs/grpo"  #: checkpoints, logs and the final summary go here
    train_split: str = "train"  #: dataset split GRPO samples its scenes from
    eval_split: str = "test"  #: split scored before, during (eval_every) and after training
    #: "scene_replay": one step per scene (the paper); "closed_loop": episodes in the closed-loop world
    #: (`explorevla_rl.training.closed_loop_grpo`)
    env: str = "scene_replay"
    # ---- sampling
    group_size: int = defaults.GROUP_SIZE  #: G trajectories per scene
    batch_size: int = 4 * defaults.GROUP_SIZE  #: rows per collection (scenes x G)
    minibatch_size: int = 2 * defaults.GROUP_SIZE  #: rows per gradient step (whole groups)
    steps: int = 100  #: collections (each followed by `epochs` passes of minibatch updates)
    epochs: int = 1  #: K passes over each collection
    # ---- optimisation
    learning_rate: float = defaults.STAGE2_LR  #: AdamW learning rate
    #: "constant", or "cosine" (from learning_rate down to a tenth of it at the last of `steps`)
    lr_schedule: str = "constant"
    weight_decay: float = 0.0  #: AdamW weight decay
    max_grad_norm: float = 1.0  #: gradients are clipped to this global norm
    clip_epsilon: float = defaults.CLIP_EPSILON  #: PPO-style clip range of the importance ratio
    clip_epsilon_high: float | None = None  #: asymmetric upper clip (DAPO); None = clip_epsilon
    kl_coef: float = defaults.KL_COEF  #: weight beta of the KL penalty to the reference policy (0: none)
    #: "k1", "k2" (gradient of KL(pi || ref)), "k3" (gradient of KL(ref || pi)) or "analytic" (closed form)
    kl_estimator: str = "k3"
    hold_coef: float = 0.0  #: weight of the penalty on the mean's move in directions the noise holds
    bc_coef: float = 0.0  #: weight of behaviour cloning on the expert trajectory (L1 / model pose scale)
    advantage_scale: str = "group"  #: "group" (GRPO), "none" (Dr. GRPO) or "batch"
    # ---- exploration
    #: how samples explore around the planned mean: "per_pose" (the head's Gaussian per coordinate),
    #: "time_basis" (smooth x/y offsets) or "kinematic" (smooth speed/direction offsets), see
    #: explorevla_rl.policies.noise
    noise: str = "per_pose"
    noise_settings: dict[str, Any] = field(default_factory=dict)  #: the noise model's arguments (stds ...)
    #: what trains: "lora" (LoRA adapters and the trajectory head of the stage-1 model) or "residual" (a
    #: small head from the ego status to the noise model's coefficients, added to the frozen stage-1
    #: plan: `explorevla_rl.policies.ResidualPlanner`; the reference policy is stage 1 itself)
    policy: str = "lora"
    #: policy="residual": the head also reads the frozen plan's poses, not only the ego status
    residual_reads_plan: bool = False
    #: policy="residual": the head also reads the agents ahead as this `AgentPerception` checkpoint
    #: (``explorevla-rl train-perception``) sees them in the frames; None: the ego status alone
    perception_checkpoint: str | None = None
    # ---- LoRA
    lora_rank: int = defaults.LORA_RANK  #: rank of the LoRA adapters
    lora_alpha: float = defaults.LORA_ALPHA  #: LoRA scaling alpha (the update is scaled by alpha / rank)
    lora_target_modules: tuple[str, ...] | None = None  #: None = the model's default list
    train_head: bool = True  #: also train the trajectory head
    #: floor on the policy's log_std (per coordinate, before exp); None keeps the stage-1 model's own
    #: bound. A sharp stage-1 head has a tiny std, so G samples barely differ and log-probs move by tens
    #: of nats per update; below the floor log_std gets no gradient (only the mean trains there)
    min_log_std: float | None = None
    # ---- reward
    #: "safety_gated" (PDMS + gated bonus), "pdms", "bonus" (bonus alone, PDMS logged), any reward-term
    #: name (`explorevla_rl.rewards.available_reward_terms`: built-ins and installed plug-ins) or an
    #: import path "pkg.mod:Name"; None: only the reward_terms
    reward: str | None = "safety_gated"
    #: more terms added to the reward, each "NAME[:WEIGHT]" (weight 1 by default): R = reward + sum w_i t_i
    reward_terms: tuple[str, ...] = ()
    pdm_version: str = "v1"  #: NAVSIM scorer of the reward and of evaluation: "v1" (PDMS) or "v2" (EPDMS)
    safety_delta: float = defaults.SAFETY_DELTA  #: the bonus counts only where PDMS > delta
    bonus_weight: float = defaults.BONUS_WEIGHT  #: lambda: the weight of the exploration bonus
    #: the world model's signal behind the bonus: "entropy" (the paper's plain normalized mean token
    #: entropy) or "entropy_gain" (that entropy above the entropy of the model's own plan for the scene,
    #: with the stage-1 checkpoint's "entropy_gain" normalizer)
    bonus_signal: str = "entropy"
    # ---- evaluation, logging, checkpoints
    eval_every: int = 0  #: evaluate every so many steps (0: only before and after)
    eval_max_scenes: int | None = None  #: evaluate on at most this many scenes of eval_split
    #: a fixed probe set (the first `probe_scenes` scenes of train_split, G samples each with fixed noise)
    #: scored every `probe_every` steps: a learning curve that is not confounded by the scene draw
    probe_every: int = 0
    probe_scenes: int = 32
    checkpoint_every: int = 10  #: write ``out_dir/checkpoints/last.pt`` every so many steps (0: at the end)
    logger: str = "csv"  #: TorchRL logger under out_dir/logs: "csv", "tensorboard", "wandb" or "none"
    exp_name: str = "grpo"  #: experiment name of the logger
    progress: bool = True  #: tqdm progress bar
    # ---- run control
    seed: int = 0  #: seeds the scene draws, the sampling noise and the minibatch order
    device: str = "auto"  #: "auto" (cuda when available), "cpu", "cuda", "cuda:1", ...
    resume: bool = False  #: continue from ``out_dir/checkpoints/last.pt`` when it exists
    stop_after: int | None = None  #: stop this invocation after so many steps (resume later)
    #: reward workers: 0 scores in this process (TorchRL `Collector`); N >= 1 runs TorchRL's
    #: `MultiSyncCollector` with N worker processes, each with its own env, scene shard and reward
    collector_workers: int = 0
    #: where the workers run: "process" (local processes) or "ray" (`Collector(backend="ray")`)
    collector_backend: str = "process"
    extra: dict[str, Any] = field(default_factory=dict)  #: free-form notes stored with the run

    def __post_init__(self) -> None:
        if isinstance(self.lora_target_modules, list):
            self.lora_target_modules = tuple(self.lora_target_modules)
        if isinstance(self.reward_terms, list):
            self.reward_terms = tuple(self.reward_terms)
        _positive_int(self, "group_size", "steps", "epochs", "batch_size", "minibatch_size", "lora_rank")
        if self.group_size < 2:
            raise ValueError(f"group_size={self.group_size}: a group of one trajectory has zero advantage; "
                             "set group_size >= 2 (the paper uses 8)")
        if self.batch_size % self.group_size:
            nearest = self.group_size * max(1, self.batch_size // self.group_size)
            raise ValueError(f"batch_size={self.batch_size} is not a multiple of group_size="
                             f"{self.group_size}: each collection holds whole groups; set batch_size to a "
                             f"multiple of {self.group_size} (e.g. {nearest})")
        if self.minibatch_size % self.group_size:
            raise ValueError(f"minibatch_size={self.minibatch_size} is not a multiple of group_size="
                             f"{self.group_size}: groups are never split across minibatches; set "
                             f"minibatch_size to a multiple of {self.group_size}")
        if self.batch_size % self.minibatch_size:
            raise ValueError(f"minibatch_size={self.minibatch_size} does not divide batch_size="
                             f"{self.batch_size}; "
                             f"set minibatch_size to a divisor of {self.batch_size} that is a multiple of "
                             f"{self.group_size}")
        check_number("learning_rate", self.learning_rate, gt=0, hint=f"the paper uses {defaults.STAGE2_LR}")
        for name in ("weight_decay", "kl_coef", "bonus_weight", "hold_coef", "bc_coef"):
            check_number(name, getattr(self, name), ge=0)
        check_number("max_grad_norm", self.max_grad_norm, gt=0)
        check_clip_epsilon("clip_epsilon", self.clip_epsilon)
        check_clip_epsilon("clip_epsilon_high", self.clip_epsilon_high, optional=True)
        check_number("safety_delta", self.safety_delta, ge=0, le=1, hint="it is a PDM score threshold")
        check_number("min_log_std", self.min_log_std, ge=-20.0, le=2.0, optional=True,
                     hint="a plausible log standard deviation (e.g. -1.5: a 0.22 m std), or None")
        check_number("lora_alpha", self.lora_alpha, gt=0)
        _choice(self, "env", ENVS)
        _check_reward(self)
        _choice(self, "pdm_version", PDM_VERSIONS)
        _choice(self, "kl_estimator", KL_ESTIMATORS)
        _choice(self, "advantage_scale", ADVANTAGE_SCALES)
        _choice(self, "lr_schedule", LR_SCHEDULES)
        _choice(self, "bonus_signal", BONUS_SIGNALS)
        _choice(self, "noise", NOISE_MODELS)
        _choice(self, "policy", POLICIES)
        if self.perception_checkpoint is not None and self.policy != "residual":
            raise ValueError(f"perception_checkpoint={self.perception_checkpoint!r} is read by the residual "
                             f"policy's head, but policy={self.policy!r}; set policy='residual' or "
                             "perception_checkpoint=None")
        if self.policy == "residual" and self.min_log_std is not None:
            raise ValueError(f"min_log_std={self.min_log_std} floors the stage-1 model's std, which "
                             "policy='residual' keeps frozen; set min_log_std=None (use a fixed-std noise)")
        self.noise_settings = dict(self.noise_settings)
        unknown = sorted(set(self.noise_settings) - set(NOISE_SETTINGS[self.noise]))
        if unknown:  # the values are checked by the model itself when the run builds it (torch)
            raise ValueError(f"noise_settings {unknown} are not settings of noise={self.noise!r}; it takes "
                             f"{list(NOISE_SETTINGS[self.noise])}")
        if self.noise != "per_pose" and self.min_log_std is not None:
            raise ValueError(f"min_log_std={self.min_log_std} floors the per-pose Gaussian's std, but noise="
                             f"{self.noise!r} has fixed stds (noise_settings); set min_log_std=None")
        _choice(self, "logger", LOGGERS)
        for name in ("eval_every", "checkpoint_every", "probe_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 0 (0 switches it off)")
        if (not isinstance(self.collector_workers, int) or isinstance(self.collector_workers, bool)
                or self.collector_workers < 0):
            raise ValueError(f"collector_workers={self.collector_workers!r} must be an int >= 0 (0: score "
                             "rewards in the training process)")
        if self.collector_workers and self.scenes_per_batch % self.collector_workers:
            divisors = [n for n in range(1, self.scenes_per_batch + 1) if self.scenes_per_batch % n == 0]
            raise ValueError(f"collector_workers={self.collector_workers} does not divide the "
                             f"{self.scenes_per_batch} scenes of a collection (batch_size={self.batch_size} "
                             f"/ group_size={self.group_size}): each worker scores whole groups; set "
                             f"collector_workers to one of {divisors} or change batch_size")
        _choice(self, "collector_backend", COLLECTOR_BACKENDS)
        _positive_int(self, "probe_scenes")
        for name in ("eval_max_scenes", "stop_after"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name}={value} must be >= 1 or None")
        if not (self.device == "auto" or self.device == "cpu" or self.device.startswith(("cuda", "mps"))):
            raise ValueError(f"device={self.device!r} is not a device; use 'auto', 'cpu', 'cuda' or "
                             "'cuda:<index>'")

    # ----------------------------------------------------------------------------------------------
    @property
    def scenes_per_batch(self) -> int:
        """Scenes (groups) per collection."""
        return self.batch_size // self.group_size

    def noise_model(self) -> Any:
        """The exploration noise model (`explorevla_rl.policies.noise`) of ``noise``, ``noise_settings``."""
        from explorevla_rl.policies.noise import make_noise  # torch: not needed to parse a command line

        try:
            return make_noise(self.noise, **self.noise_settings)
        except ValueError as err:
            raise ValueError(f"noise={self.noise!r}, noise_settings={self.noise_settings}: {err}") from err

    @property
    def checkpoint_path(self) -> Path:
        return Path(self.out_dir) / "checkpoints" / "last.pt"

    def replace(self, **changes: Any) -> GRPOConfig:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        if out["lora_target_modules"] is not None:
            out["lora_target_modules"] = list(out["lora_target_modules"])
        out["reward_terms"] = list(out["reward_terms"])
        return out

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> GRPOConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown GRPOConfig field(s) {unknown}; known fields: {sorted(known)}")
        return cls(**values)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


def _positive_int(config: GRPOConfig, *names: str) -> None:
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name}={value!r} must be a positive integer")


def _check_reward(config: GRPOConfig) -> None:
    """``reward`` and every ``reward_terms`` name must be a recipe, a known term or an import path."""
    if config.reward is None and not config.reward_terms:
        raise ValueError("reward=None needs reward_terms (e.g. ('pdm:1.0', 'lane_centering:0.1')); or set "
                         f"reward to one of {REWARDS} or a reward-term name")
    recipes = {name: "recipe" for name in REWARDS}
    specs = [("reward", config.reward)] if config.reward is not None else []
    specs += [("reward_terms", spec) for spec in config.reward_terms]
    for field_name, spec in specs:
        if not isinstance(spec, str):
            raise ValueError(f"{field_name} holds {spec!r}; reward terms are named by str (NAME[:WEIGHT])")
        name = parse_term_spec(spec)[0] if field_name == "reward_terms" else spec
        try:
            check_reward_name(name, extra=recipes)
        except LookupError as err:
            raise ValueError(f"{field_name}: {err}") from None


def _choice(config: GRPOConfig, name: str, allowed: tuple[str, ...]) -> None:
    if getattr(config, name) not in allowed:
        raise ValueError(f"{name}={getattr(config, name)!r} is not one of {allowed}")


def paper(**overrides: Any) -> GRPOConfig:
    """The paper's stage-2 settings (G = 8, lr 3e-6, clip 0.1, KL 0.01, delta 0.9, lambda 0.5, rank 32)."""
    return GRPOConfig(**overrides)


#: what ``small_cpu(policy="residual")`` changes (any of them may still be overridden): a small head over
#: the frozen planner takes larger steps on larger batches (32 scenes), explores speed and a narrow
#: direction offset (0.005 rad at the horizon: wider direction noise near the road's edge teaches the mean
#: to keep away from the edge rather than to follow the lane), and needs no anchor (it cannot move the
#: plan outside its basis); the advantages are scaled by the batch's reward std, because GRPO's
#: per-group std turns the step against the expected reward here; the rate decays (cosine), because at a
#: constant rate the head wanders off what it found once its gradient is mostly noise; and it explores a
#: step towards the plan's degree-2 polynomial fit in time (std 0.5 of the whole step), because the stage-1
#: planner's poses jitter (a last pose that falls short fails comfort in 8 % of the scenes) and no speed or
#: direction offset can remove that (benchmarks/results/training.md)
RESIDUAL_SETTINGS: dict[str, Any] = dict(
    batch_size=32 * defaults.GROUP_SIZE, minibatch_size=16 * defaults.GROUP_SIZE, steps=600, epochs=1,
    learning_rate=1e-2, lr_schedule="cosine", kl_coef=0.0, hold_coef=0.0, bc_coef=0.0,
    advantage_scale="batch",
    noise_settings={"explore_direction": True, "direction_std_rad": (0.005, 0.005), "smoothing_std": 0.5},
)


def small_cpu(**overrides: Any) -> GRPOConfig:
    """A few-minute run on a 2-core CPU with the tiny synthetic model (the main job's preset).

    Keeps the paper's group size, clip range, gate and bonus weight; smaller batches and a LoRA rank
    below the tiny model's width. Exploration is the kinematic noise model: each sampled trajectory is
    the planned one with a smooth speed offset and a smooth direction offset (fixed stds), so every
    sample is a drivable alternative plan; independent per-pose noise (``noise="per_pose"``, the
    paper's sampling) breaks samples rather than varying plans. The policy is anchored to stage 1
    (the analytic KL at 0.3, a hold penalty on the mean's moves that the noise does not explore, and
    behaviour cloning on the logged expert), because on the synthetic world unanchored GRPO trades
    rare safety failures for small progress gains as it trains longer. ``noise="per_pose"`` floors the
    policy's own std instead (``min_log_std=-2.0`` unless given). What each choice measured:
    benchmarks/results/training.md. The paper's values stay in `paper`.
    """
    values: dict[str, Any] = dict(
        batch_size=4 * defaults.GROUP_SIZE, minibatch_size=2 * defaults.GROUP_SIZE, steps=60, epochs=2,
        learning_rate=5e-5, min_log_std=None, noise="kinematic", kl_coef=0.3, kl_estimator="analytic",
        hold_coef=1.0, bc_coef=3.0, lora_rank=8, lora_alpha=16, checkpoint_every=10, eval_every=0,
        probe_every=10,
    )
    if overrides.get("noise") == "per_pose" and "min_log_std" not in overrides:
        values["min_log_std"] = -2.0  # per-pose noise uses the policy's own std, floored (std >= 0.135)
    if overrides.get("policy") == "residual":
        values.update(RESIDUAL_SETTINGS)
    values.update(overrides)
    return GRPOConfig(**values)

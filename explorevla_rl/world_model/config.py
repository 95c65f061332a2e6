"""Validated configuration dataclasses of the world model: tokenizer, unified model, stage-1 training.

The defaults are small enough to train on a laptop CPU in minutes: 64 x 112 images, 16 x 16 patches as
in the paper (4 x 7 tokens per frame), a 256-code LFQ codebook, a 4-layer d=128 transformer. The
``paper()`` presets hold the paper's scale (256 x 448 images, 16 x 16 patches, K = 8192, stage-1
learning rate 3e-5), read from `explorevla_rl.defaults`.

Example:
    >>> from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    >>> tok = TokenizerConfig()
    >>> tok.tokens_hw, tok.codebook_size
    ((4, 7), 256)
    >>> ModelConfig.paper().tokenizer.tokens_hw
    (16, 28)
    >>> TokenizerConfig(codebook_size=300)
    Traceback (most recent call last):
    ...
    ValueError: TokenizerConfig.codebook_size must be a power of two (LFQ uses log2 K bits), got 300
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from explorevla_rl import defaults, schema
from explorevla_rl.validation import check_number

__all__ = ["ModelConfig", "Stage1Config", "TokenizerConfig", "config_from_dict"]


#: upper bounds of the integer sizes: far above any model this library builds; a config beyond them is a
#: damaged or crafted file (building the model loops over some of them, even on the meta device)
MAX_SIZES = {"dim": 1 << 16, "num_layers": 1024, "num_heads": 1024, "num_frames": 256, "state_dim": 4096,
             "num_poses": 4096, "text_len": 1 << 16, "image_side": 1 << 14, "codebook_size": 1 << 24,
             "channels": 1 << 16}


def _sizes(owner: str, **values: tuple[int, int]) -> None:
    """Each ``name=(value, limit)`` an int in ``[1, limit]``, refused by name otherwise."""
    for name, (value, limit) in values.items():
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 1 <= value <= limit:
            raise ValueError(f"{owner}.{name} must be an integer in [1, {limit}], got {value!r}")


def _positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        check_number(f"{owner}.{name}", value, gt=0)


def _non_negative(owner: str, **values: float) -> None:
    for name, value in values.items():
        check_number(f"{owner}.{name}", value, ge=0)


@dataclass
class TokenizerConfig:
    """The convolutional LFQ image tokenizer (one for RGB, one for log-depth, same shape).

    ``downsample`` must be a power of two (each factor 2 is one stride-2 stage); the latent grid is
    ``image_hw / downsample``. Depth in metres is clipped to ``[depth_min_m, depth_max_m]`` and
    log-normalized to [-1, 1] before encoding.

    Example:
        >>> cfg = TokenizerConfig(image_hw=(16, 32), downsample=8, codebook_size=16)
        >>> cfg.tokens_hw, cfg.tokens_per_frame, cfg.codebook_bits, cfg.num_stages
        ((2, 4), 8, 4, 3)
        >>> TokenizerConfig(image_hw=(20, 32), downsample=8)
        Traceback (most recent call last):
        ...
        ValueError: TokenizerConfig.image_hw (20, 32) must be divisible by downsample 8
    """

    image_hw: tuple[int, int] = defaults.IMAGE_HW_SMALL
    downsample: int = 16
    codebook_size: int = 256
    base_channels: int = 8
    max_channels: int = 64
    depth_min_m: float = 1.0
    depth_max_m: float = 100.0
    entropy_loss_weight: float = 0.1
    commitment_loss_weight: float = 0.25

    def __post_init__(self) -> None:
        if not isinstance(self.image_hw, tuple | list) or len(self.image_hw) != 2:
            raise ValueError(f"TokenizerConfig.image_hw must be (H, W), got {self.image_hw!r}")
        side, channels = MAX_SIZES["image_side"], MAX_SIZES["channels"]
        _sizes("TokenizerConfig", image_height=(self.image_hw[0], side), image_width=(self.image_hw[1], side),
               codebook_size=(self.codebook_size, MAX_SIZES["codebook_size"]),
               downsample=(self.downsample, side), base_channels=(self.base_channels, channels),
               max_channels=(self.max_channels, channels))
        self.image_hw = tuple(int(v) for v in self.image_hw)  # JSON gives lists
        if self.codebook_size < 2 or self.codebook_size & (self.codebook_size - 1):
            raise ValueError(
                "TokenizerConfig.codebook_size must be a power of two (LFQ uses log2 K bits), "
                f"got {self.codebook_size}"
            )
        if self.downsample < 2 or self.downsample & (self.downsample - 1):
            raise ValueError(f"TokenizerConfig.downsample must be a power of two >= 2, got {self.downsample}")
        for side in self.image_hw:
            if side % self.downsample:
                raise ValueError(
                    f"TokenizerConfig.image_hw {self.image_hw} must be divisible by downsample "
                    f"{self.downsample}"
                )
        _positive(
            "TokenizerConfig",
            base_channels=self.base_channels,
            max_channels=self.max_channels,
            depth_min_m=self.depth_min_m,
            depth_max_m=self.depth_max_m,
        )
        _non_negative(
            "TokenizerConfig",
            entropy_loss_weight=self.entropy_loss_weight,
            commitment_loss_weight=self.commitment_loss_weight,
        )
        if not self.depth_max_m > self.depth_min_m:
            raise ValueError(
                f"TokenizerConfig.depth_max_m ({self.depth_max_m}) must exceed depth_min_m "
                f"({self.depth_min_m})"
            )

    @property
    def codebook_bits(self) -> int:
        return int(math.log2(self.codebook_size))

    @property
    def num_stages(self) -> int:
        return int(math.log2(self.downsample))

    @property
    def tokens_hw(self) -> tuple[int, int]:
        return (self.image_hw[0] // self.downsample, self.image_hw[1] // self.downsample)

    @property
    def tokens_per_frame(self) -> int:
        h, w = self.tokens_hw
        return h * w

    @classmethod
    def paper(cls) -> TokenizerConfig:
        """Real scale: 256 x 448 images, 16 x 16 patches, K = 8192."""
        return cls(
            image_hw=defaults.IMAGE_HW_REAL,
            downsample=16,
            codebook_size=defaults.CODEBOOK_SIZE_REAL,
            base_channels=64,
            max_channels=256,
        )


@dataclass
class ModelConfig:
    """The unified planning-and-generation transformer.

    Sequence layout (fixed length, so that the G candidates of a scene align position by position)::

        [command text (text_len) | ego (1) | frame 0 .. frame T (M each) | trajectory slot (P) |
         future RGB (M) | future depth (M)]

    The trajectory slot holds the trajectory embedding in world-model mode and ``P`` learned plan queries
    in planning mode; the trajectory head reads the plan queries' hidden states.

    Example:
        >>> import json
        >>> cfg = ModelConfig(dim=32, num_heads=2, joint_future_block=True)
        >>> config_from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg  # a checkpoint's config.json
        True
        >>> ModelConfig(dim=30, num_heads=4)
        Traceback (most recent call last):
        ...
        ValueError: ModelConfig.dim (30) must be divisible by num_heads (4)
    """

    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    dim: int = 128
    num_layers: int = 4
    num_heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    num_frames: int = defaults.NUM_PAST_FRAMES + 1
    state_dim: int = schema.STATE_DIM
    num_poses: int = schema.NUM_POSES
    text_len: int = 4
    joint_future_block: bool = False
    attn_implementation: str = "sdpa"
    #: scales that bring trajectory coordinates (x m, y m, heading rad) to order 1
    pose_scale: tuple[float, float, float] = (20.0, 5.0, 0.5)
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    def __post_init__(self) -> None:
        if isinstance(self.tokenizer, dict):
            self.tokenizer = TokenizerConfig(**self.tokenizer)
        if not isinstance(self.tokenizer, TokenizerConfig):
            raise ValueError(
                f"ModelConfig.tokenizer must be a TokenizerConfig or its dict, got {self.tokenizer!r}"
            )
        _sizes("ModelConfig", **{name: (getattr(self, name), MAX_SIZES[name]) for name in (
            "dim", "num_layers", "num_heads", "num_frames", "state_dim", "num_poses", "text_len")})
        if not isinstance(self.pose_scale, tuple | list):
            raise ValueError(f"ModelConfig.pose_scale must be 3 positive numbers, got {self.pose_scale!r}")
        self.pose_scale = tuple(float(v) for v in self.pose_scale)
        _positive(
            "ModelConfig",
            dim=self.dim,
            num_layers=self.num_layers,
            num_heads=self.num_heads,
            mlp_ratio=self.mlp_ratio,
            num_frames=self.num_frames,
            state_dim=self.state_dim,
            num_poses=self.num_poses,
            text_len=self.text_len,
        )
        if self.dim % self.num_heads:
            raise ValueError(
                f"ModelConfig.dim ({self.dim}) must be divisible by num_heads ({self.num_heads})"
            )
        if self.attn_implementation not in ("sdpa", "eager"):
            raise ValueError(
                f"ModelConfig.attn_implementation must be 'sdpa' or 'eager', got {self.attn_implementation!r}"
            )
        check_number("ModelConfig.dropout", self.dropout, ge=0.0, lt=1.0)
        if len(self.pose_scale) != 3:
            raise ValueError(f"ModelConfig.pose_scale must be 3 positive numbers, got {self.pose_scale}")
        for axis, scale in zip(("x", "y", "heading"), self.pose_scale):
            check_number(f"ModelConfig.pose_scale ({axis})", scale, gt=0)
        check_number("ModelConfig.log_std_min", self.log_std_min)
        check_number("ModelConfig.log_std_max", self.log_std_max)
        if not self.log_std_min < self.log_std_max:
            raise ValueError("ModelConfig.log_std_min must be < log_std_max")

    @classmethod
    def paper(cls) -> ModelConfig:
        """The paper's image scale with a larger transformer (still a stand-in for Show-o's Phi-1.5)."""
        return cls(tokenizer=TokenizerConfig.paper(), dim=1024, num_layers=24, num_heads=16)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class Stage1Config:
    """Stage 1 (imitation): tokenizer (if none given), pre-training, then supervised fine-tuning.

    Pre-training feeds the ground-truth trajectory and trains the future-image loss only; SFT adds the
    trajectory loss (Gaussian NLL + ``l1_weight`` x L1) of the plan queries. The small defaults use
    ``lr=1e-3`` (a few hundred steps on CPU); ``paper()`` uses the paper's ``defaults.STAGE1_LR``.
    ``calibration_scenes`` train-split scenes calibrate the `EntropyNormalizer` saved with the checkpoint.

    Example:
        >>> cfg = Stage1Config.paper(scenes="scenes", out="runs/stage1", sft_steps=0)
        >>> cfg.out.name, cfg.lr == defaults.STAGE1_LR, cfg.model.tokenizer.tokens_hw
        ('stage1', True, (16, 28))
        >>> Stage1Config(scenes="scenes", out="runs/stage1", pretrain_steps=0, sft_steps=0)
        Traceback (most recent call last):
        ...
        ValueError: Stage1Config needs pretrain_steps + sft_steps > 0
    """

    scenes: Path
    out: Path
    model: ModelConfig = field(default_factory=ModelConfig)
    tokenizer_checkpoint: Path | None = None
    tokenizer_steps: int = 300
    tokenizer_batch_size: int = 8
    tokenizer_lr: float = 2e-3
    pretrain_steps: int = 500
    sft_steps: int = 300
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    image_loss_weight: float = 1.0
    traj_loss_weight: float = 1.0
    l1_weight: float = 1.0
    calibration_scenes: int = 64
    #: counterfactual futures (synthetic scenes: rendered with `render_future`), see `counterfactuals`
    counterfactuals_per_scene: int = 0
    counterfactual_fraction: float = 0.5
    counterfactual_speed_range: tuple[float, float] = (0.5, 1.6)
    counterfactual_max_angle_rad: float = 0.0
    checkpoint_every: int = 100
    log_every: int = 10
    seed: int = 0
    device: str = "cpu"
    resume: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        self.scenes, self.out = Path(self.scenes), Path(self.out)
        if self.tokenizer_checkpoint is not None:
            self.tokenizer_checkpoint = Path(self.tokenizer_checkpoint)
        if isinstance(self.model, dict):
            self.model = ModelConfig(**self.model)
        _positive(
            "Stage1Config",
            batch_size=self.batch_size,
            lr=self.lr,
            tokenizer_lr=self.tokenizer_lr,
            checkpoint_every=self.checkpoint_every,
            log_every=self.log_every,
            grad_clip=self.grad_clip,
        )
        _non_negative(
            "Stage1Config",
            weight_decay=self.weight_decay,
            image_loss_weight=self.image_loss_weight,
            traj_loss_weight=self.traj_loss_weight,
            l1_weight=self.l1_weight,
            counterfactual_max_angle_rad=self.counterfactual_max_angle_rad,
        )
        for name in ("tokenizer_steps", "pretrain_steps", "sft_steps", "calibration_scenes"):
            if getattr(self, name) < 0:
                raise ValueError(f"Stage1Config.{name} must be >= 0, got {getattr(self, name)}")
        self.counterfactual_speed_range = tuple(float(v) for v in self.counterfactual_speed_range)
        for bound, factor in zip(("low", "high"), self.counterfactual_speed_range):
            check_number(f"Stage1Config.counterfactual_speed_range ({bound})", factor, gt=0)
        check_number("Stage1Config.counterfactual_fraction", self.counterfactual_fraction, ge=0.0, le=1.0)
        if self.counterfactuals_per_scene < 0 or self.counterfactual_max_angle_rad < 0:
            raise ValueError(
                "Stage1Config.counterfactuals_per_scene and counterfactual_max_angle_rad must be >= 0"
            )
        if self.pretrain_steps + self.sft_steps == 0:
            raise ValueError("Stage1Config needs pretrain_steps + sft_steps > 0")

    @classmethod
    def paper(cls, *, scenes: Path, out: Path, **overrides: Any) -> Stage1Config:
        """The paper's scale: ``ModelConfig.paper()`` and AdamW at ``defaults.STAGE1_LR``."""
        values: dict[str, Any] = dict(
            model=ModelConfig.paper(),
            lr=defaults.STAGE1_LR,
            tokenizer_lr=1e-4,
            tokenizer_steps=20_000,
            pretrain_steps=20_000,
            sft_steps=10_000,
            batch_size=32,
            checkpoint_every=1000,
            log_every=50,
        )
        values.update(overrides)
        return cls(scenes=scenes, out=out, **values)


def config_from_dict(data: dict[str, Any]) -> ModelConfig:
    """Rebuild a `ModelConfig` from its ``to_dict()`` (e.g. a checkpoint's JSON)."""
    return ModelConfig(**data)

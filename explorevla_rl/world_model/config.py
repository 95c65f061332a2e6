"""Validated configuration dataclasses of the world model: tokenizer, unified model, stage-1 training.

The defaults are small enough for a laptop CPU: 64 x 112 images, 8 x 8 patches (8 x 14 tokens per frame,
enough to keep lane markings and distant agents), a 1024-code LFQ codebook (the package ships trained
weights for this tokenizer, `explorevla_rl.world_model.pretrained`), a 4-layer d=128 transformer. The
``paper()`` presets hold the paper's scale (256 x 448 images, 16 x 16 patches, K = 8192, stage-1
learning rate 3e-5), read from `explorevla_rl.defaults`.

Example:
    >>> from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    >>> tok = TokenizerConfig()
    >>> tok.tokens_hw, tok.codebook_size
    ((8, 14), 1024)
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from explorevla_rl import defaults, schema

__all__ = ["ModelConfig", "Stage1Config", "TokenizerConfig", "config_from_dict"]


def _positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not value > 0:
            raise ValueError(f"{owner}.{name} must be > 0, got {value!r}")


#: what a tokenizer config saved before ``architecture`` existed was built with
_LEGACY_TOKENIZER = {"architecture": "conv", "space_to_depth": 1, "l1_weight": 1.0, "mse_weight": 0.0}


@dataclass
class TokenizerConfig:
    """The convolutional LFQ image tokenizer (one for RGB, one for log-depth, same shape).

    ``downsample`` must be a power of two: the frame is first cut into ``space_to_depth`` x
    ``space_to_depth`` pixel blocks stacked as channels (so the first convolutions run at that lower
    resolution), then each further factor 2 is one stride-2 stage; the latent grid is
    ``image_hw / downsample``. ``architecture`` ``"residual"`` uses residual blocks (a per-pixel channel
    norm, SiLU, two 3 x 3 convolutions: a patch's code depends on its neighbourhood only), ``"conv"`` the
    single convolution blocks (with GroupNorm) of earlier checkpoints. Depth in
    metres is clipped to ``[depth_min_m, depth_max_m]`` and log-normalized to [-1, 1] before encoding.

    Reconstruction loss: ``l1_weight`` x L1 + ``mse_weight`` x squared error (in [-1, 1] units). The squared
    error is what keeps small high-contrast objects: an L1 gradient has the same size at every pixel, so
    the few pixels of a lane marking or a distant car (a few per cent of the frame) lose to the large flat
    areas, while a squared error's gradient grows with the error where those objects are missing.

    Example:
        >>> cfg = TokenizerConfig(image_hw=(16, 32), downsample=8, codebook_size=16)
        >>> cfg.tokens_hw, cfg.tokens_per_frame, cfg.codebook_bits, cfg.num_stages
        ((2, 4), 8, 4, 2)
        >>> TokenizerConfig(image_hw=(20, 32), downsample=8)
        Traceback (most recent call last):
        ...
        ValueError: TokenizerConfig.image_hw (20, 32) must be divisible by downsample 8
        >>> TokenizerConfig.from_dict({"downsample": 16}).architecture  # saved before the field existed
        'conv'
    """

    image_hw: tuple[int, int] = defaults.IMAGE_HW_SMALL
    downsample: int = 8
    codebook_size: int = 1024
    base_channels: int = 32
    max_channels: int = 128
    space_to_depth: int = 2
    architecture: str = "residual"
    depth_min_m: float = 1.0
    depth_max_m: float = 100.0
    entropy_loss_weight: float = 0.1
    commitment_loss_weight: float = 0.25
    l1_weight: float = 0.0
    mse_weight: float = 10.0

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TokenizerConfig:
        """From ``dataclasses.asdict`` (a checkpoint's JSON); configs saved before ``architecture`` existed
        get the values they were built with."""
        values = dict(data)
        if "architecture" not in values:
            for name, value in _LEGACY_TOKENIZER.items():
                values.setdefault(name, value)
        return cls(**values)

    def __post_init__(self) -> None:
        self.image_hw = tuple(int(v) for v in self.image_hw)  # JSON gives lists
        if len(self.image_hw) != 2:
            raise ValueError(f"TokenizerConfig.image_hw must be (H, W), got {self.image_hw!r}")
        if self.codebook_size < 2 or self.codebook_size & (self.codebook_size - 1):
            raise ValueError(
                "TokenizerConfig.codebook_size must be a power of two (LFQ uses log2 K bits), "
                f"got {self.codebook_size}"
            )
        if self.downsample < 2 or self.downsample & (self.downsample - 1):
            raise ValueError(f"TokenizerConfig.downsample must be a power of two >= 2, got {self.downsample}")
        if self.space_to_depth < 1 or self.space_to_depth & (self.space_to_depth - 1) or \
                self.space_to_depth >= self.downsample:
            raise ValueError(
                "TokenizerConfig.space_to_depth must be a power of two below downsample "
                f"({self.downsample}), got {self.space_to_depth}"
            )
        if self.architecture not in ("residual", "conv"):
            raise ValueError(
                f"TokenizerConfig.architecture must be 'residual' or 'conv', got {self.architecture!r}"
            )
        if min(self.l1_weight, self.mse_weight) < 0 or self.l1_weight + self.mse_weight == 0:
            raise ValueError(
                "TokenizerConfig.l1_weight and mse_weight must be >= 0 and not both 0, got "
                f"{self.l1_weight}, {self.mse_weight}"
            )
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
        """Stride-2 stages after the space-to-depth rearrangement."""
        return int(math.log2(self.downsample // self.space_to_depth))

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
            self.tokenizer = TokenizerConfig.from_dict(self.tokenizer)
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
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ModelConfig.dropout must be in [0, 1), got {self.dropout}")
        if len(self.pose_scale) != 3 or min(self.pose_scale) <= 0:
            raise ValueError(f"ModelConfig.pose_scale must be 3 positive numbers, got {self.pose_scale}")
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

    The image loss is ``image_loss_weight * (rgb_loss_weight * RGB + depth_loss_weight * depth) / 2``;
    a weight of 0 drops that generation objective (the paper's Table 4 ablation; with both 0 there is
    nothing to pre-train, so ``pretrain_steps`` must be 0). ``sft_image_rows``: in SFT only the first so
    many rows of each batch also carry the image loss (the future frames, most of a step's cost, run for
    those rows only; the trajectory loss uses all); ``None``: every row.

    Tokenizer: ``tokenizer_checkpoint`` if given; otherwise the tokenizer shipped with the package for
    the model's `TokenizerConfig` (`explorevla_rl.world_model.pretrained`: the synthetic world's
    64 x 112 tokenizer) unless ``retrain_tokenizer``; otherwise one is trained (``tokenizer_*``).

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
    retrain_tokenizer: bool = False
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
    rgb_loss_weight: float = 1.0
    depth_loss_weight: float = 1.0
    traj_loss_weight: float = 1.0
    l1_weight: float = 1.0
    sft_image_rows: int | None = None
    calibration_scenes: int = 64
    #: counterfactual futures (synthetic scenes: rendered with `render_future`), see `counterfactuals`
    counterfactuals_per_scene: int = 0
    counterfactual_fraction: float = 0.5
    counterfactual_speed_range: tuple[float, float] = (0.5, 1.6)
    counterfactual_max_angle_rad: float = 0.0
    counterfactual_max_shift_m: float = 0.0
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
        )
        for name in ("tokenizer_steps", "pretrain_steps", "sft_steps", "calibration_scenes"):
            if getattr(self, name) < 0:
                raise ValueError(f"Stage1Config.{name} must be >= 0, got {getattr(self, name)}")
        self.counterfactual_speed_range = tuple(float(v) for v in self.counterfactual_speed_range)
        if not 0.0 <= self.counterfactual_fraction <= 1.0:
            raise ValueError(
                f"Stage1Config.counterfactual_fraction must be in [0, 1], got {self.counterfactual_fraction}"
            )
        if min(self.counterfactuals_per_scene, self.counterfactual_max_angle_rad,
               self.counterfactual_max_shift_m) < 0:
            raise ValueError(
                "Stage1Config.counterfactuals_per_scene, counterfactual_max_angle_rad and "
                "counterfactual_max_shift_m must be >= 0"
            )
        if self.pretrain_steps + self.sft_steps == 0:
            raise ValueError("Stage1Config needs pretrain_steps + sft_steps > 0")
        if min(self.rgb_loss_weight, self.depth_loss_weight, self.image_loss_weight) < 0:
            raise ValueError(
                "Stage1Config.image_loss_weight, rgb_loss_weight and depth_loss_weight must be >= 0"
            )
        if self.sft_image_rows is not None and not 0 < self.sft_image_rows <= self.batch_size:
            raise ValueError(
                f"Stage1Config.sft_image_rows must be in [1, batch_size={self.batch_size}] or None, got "
                f"{self.sft_image_rows}"
            )
        if self.pretrain_steps > 0 and not self.trains_generation:
            raise ValueError(
                "Stage1Config without a generation objective (image/rgb/depth loss weights 0) has nothing "
                f"to pre-train: set pretrain_steps=0 (got {self.pretrain_steps})"
            )

    @property
    def trains_generation(self) -> bool:
        """Whether any future-frame (RGB or depth) objective is trained."""
        return self.image_loss_weight > 0 and (self.rgb_loss_weight > 0 or self.depth_loss_weight > 0)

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

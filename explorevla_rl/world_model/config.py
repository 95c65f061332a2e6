"""Validated configuration dataclasses of the world model: tokenizer, unified model, stage-1 training.

The defaults are small enough to train on a laptop CPU in minutes: 64 x 112 images, 16 x 16 patches as
in the paper (4 x 7 tokens per frame), a 256-code LFQ codebook, a 4-layer d=128 transformer.
`TokenizerConfig.fine` is the finer tokenizer of the same frames (8 x 8 patches: 8 x 14 tokens, K = 1024,
residual blocks, squared-error reconstruction), which keeps lane markings and most agents but takes longer
to train (train it once with ``train-tokenizer --tokenizer fine`` and pass it to stage 1). The
``paper()`` presets hold the paper's scale (256 x 448 images, 16 x 16 patches, K = 8192, stage-1
learning rate 3e-5), read from `explorevla_rl.defaults`.

Example:
    >>> from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    >>> tok = TokenizerConfig()
    >>> tok.tokens_hw, tok.codebook_size
    ((4, 7), 256)
    >>> TokenizerConfig.fine().tokens_hw, TokenizerConfig.fine().codebook_size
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
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from explorevla_rl import defaults, schema
from explorevla_rl.validation import check_number

#: the planner's defaults, shared by both backbones (`ModelConfig`, `hf_backbone.BackboneConfig`): the
#: scales that bring a pose (x m, y m, heading rad) to order 1, and the clamp of its log-std head
POSE_SCALE: tuple[float, float, float] = (20.0, 5.0, 0.5)
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
#: the largest block the world model's batched inference allocates at once: the tokenizer's `encode` and
#: `decode` take their frames, and `token_entropy` its candidates, in chunks whose largest tensor (an
#: activation, one modality's logits) stays within it. A block above glibc's largest mmap threshold
#: (32 MiB) is mapped fresh by every allocation and its pages faulted in one by one: a gated GRPO step of
#: the fine tokenizer's warping model spent a quarter of its time in the kernel so
#: (`benchmarks/results/world_model.md`, round 6)
ALLOCATION_CHUNK_BYTES = 8 * 2**20

__all__ = ["ModelConfig", "Stage1Config", "TokenizerConfig", "check_tokenizer_config"]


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


#: the named tokenizer presets of the synthetic world's 64 x 112 frames (``--tokenizer NAME`` of
#: train-tokenizer, train-stage1 and the main job): the fields each changes from `TokenizerConfig`'s defaults
TOKENIZER_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "fine": {"downsample": 8, "codebook_size": 1024, "base_channels": 32, "max_channels": 128,
             "space_to_depth": 2, "architecture": "residual", "l1_weight": 0.0, "mse_weight": 10.0},
}


@dataclass
class TokenizerConfig:
    """The convolutional LFQ image tokenizer (one for RGB, one for log-depth, same shape).

    ``downsample`` must be a power of two: the frame is first cut into ``space_to_depth`` x
    ``space_to_depth`` pixel blocks stacked as channels (so the first convolutions run at that lower
    resolution), then each further factor 2 is one stride-2 stage; the latent grid is
    ``image_hw / downsample``. ``architecture`` ``"residual"`` uses residual blocks (a per-pixel channel
    norm, SiLU, two 3 x 3 convolutions: a patch's code depends on its neighbourhood only), ``"conv"`` the
    single convolution blocks with GroupNorm (the default). Depth in
    metres is clipped to ``[depth_min_m, depth_max_m]`` and log-normalized to [-1, 1] before encoding.

    Reconstruction loss: ``l1_weight`` x L1 + ``mse_weight`` x squared error (in [-1, 1] units). The squared
    error is what keeps small high-contrast objects: an L1 gradient has the same size at every pixel, so
    the few pixels of a lane marking or a distant car (a few per cent of the frame) lose to the large flat
    areas, while a squared error's gradient grows with the error where those objects are missing.
    ``edge_weight`` > 0 weighs each pixel's error by ``1 + edge_weight * edges`` (`functional.edge_map` of
    the true frame, in [0, 1]): more of the loss where markings and agent outlines are.

    Example:
        >>> cfg = TokenizerConfig(image_hw=(16, 32), downsample=8, codebook_size=16)
        >>> cfg.tokens_hw, cfg.tokens_per_frame, cfg.codebook_bits, cfg.num_stages
        ((2, 4), 8, 4, 3)
        >>> TokenizerConfig(image_hw=(20, 32), downsample=8)
        Traceback (most recent call last):
        ...
        ValueError: TokenizerConfig.image_hw (20, 32) must be divisible by downsample 8
        >>> TokenizerConfig.preset("fine").architecture, TokenizerConfig.preset("default").architecture
        ('residual', 'conv')
    """

    image_hw: tuple[int, int] = defaults.IMAGE_HW_SMALL
    downsample: int = 16
    codebook_size: int = 256
    base_channels: int = 8
    max_channels: int = 64
    space_to_depth: int = 1
    architecture: str = "conv"
    depth_min_m: float = 1.0
    depth_max_m: float = 100.0
    entropy_loss_weight: float = 0.1
    commitment_loss_weight: float = 0.25
    l1_weight: float = 1.0
    mse_weight: float = 0.0
    edge_weight: float = 0.0

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> TokenizerConfig:
        """The named preset of `TOKENIZER_PRESETS` (``"default"``, ``"fine"``) with ``overrides``."""
        if name not in TOKENIZER_PRESETS:
            raise ValueError(
                f"unknown tokenizer preset {name!r}: expected one of {sorted(TOKENIZER_PRESETS)}"
            )
        return cls(**{**TOKENIZER_PRESETS[name], **overrides})

    @classmethod
    def fine(cls, **overrides: Any) -> TokenizerConfig:
        """8 x 8 patches (8 x 14 tokens of a 64 x 112 frame), K = 1024, residual blocks after a 2 x 2
        space-to-depth, squared-error reconstruction: keeps lane markings and most agents that the default
        16 x 16 patches lose (measured in benchmarks/results/world_model.md), at several times the training
        cost."""
        return cls.preset("fine", **overrides)

    def __post_init__(self) -> None:
        if not isinstance(self.image_hw, tuple | list) or len(self.image_hw) != 2:
            raise ValueError(f"TokenizerConfig.image_hw must be (H, W), got {self.image_hw!r}")
        side, channels = MAX_SIZES["image_side"], MAX_SIZES["channels"]
        _sizes("TokenizerConfig", image_height=(self.image_hw[0], side), image_width=(self.image_hw[1], side),
               codebook_size=(self.codebook_size, MAX_SIZES["codebook_size"]),
               downsample=(self.downsample, side), space_to_depth=(self.space_to_depth, side),
               base_channels=(self.base_channels, channels), max_channels=(self.max_channels, channels))
        self.image_hw = tuple(int(v) for v in self.image_hw)  # JSON gives lists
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
        _non_negative("TokenizerConfig", l1_weight=self.l1_weight, mse_weight=self.mse_weight,
                      edge_weight=self.edge_weight)
        if self.l1_weight + self.mse_weight == 0:
            raise ValueError("TokenizerConfig.l1_weight and mse_weight must not both be 0")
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


def check_tokenizer_config(found: TokenizerConfig, expected: TokenizerConfig, *, source: object) -> None:
    """Refuse a tokenizer (``found``, read from ``source``) whose config is not ``expected``, naming every
    field that differs and the preset the tokenizer was trained with.

    Example:
        >>> check_tokenizer_config(TokenizerConfig(), TokenizerConfig(), source="tok")  # equal: no error
        >>> check_tokenizer_config(TokenizerConfig.fine(), TokenizerConfig(), source="tok")
        Traceback (most recent call last):
        ...
        ValueError: tok: the tokenizer's config differs from ModelConfig.tokenizer in downsample
        (tokenizer 8, model 16), codebook_size (1024, 256), ...; it is the 'fine' preset: build the model
        with that preset (train-stage1 --tokenizer-preset fine, TokenizerConfig.preset('fine')) or train ...
    """
    if found == expected:
        return
    diffs = [(f.name, getattr(found, f.name), getattr(expected, f.name)) for f in dataclasses.fields(found)
             if getattr(found, f.name) != getattr(expected, f.name)]
    listed = ", ".join(f"{name} ({a!r}, {b!r})" if i else f"{name} (tokenizer {a!r}, model {b!r})"
                       for i, (name, a, b) in enumerate(diffs))
    presets = [name for name in TOKENIZER_PRESETS
               if TokenizerConfig.preset(name, image_hw=found.image_hw) == found]
    hint = (f"it is the {presets[0]!r} preset: build the model with that preset (train-stage1 "
            f"--tokenizer-preset {presets[0]}, TokenizerConfig.preset({presets[0]!r}))"
            if presets else "build the model with the tokenizer's config")
    raise ValueError(
        f"{source}: the tokenizer's config differs from ModelConfig.tokenizer in {listed}; {hint} or train a "
        "tokenizer of the model's config (train-tokenizer)"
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
        >>> ModelConfig(**json.loads(json.dumps(cfg.to_dict()))) == cfg  # a checkpoint's config.json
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
    pose_scale: tuple[float, float, float] = POSE_SCALE
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX
    #: the ego MLP also reads the privileged agent features (`schema.PRIVILEGED_AGENTS_KEY`): a diagnosis
    #: model that knows where the agents ahead are, which a camera-only policy does not
    privileged_agents: bool = False
    #: the future positions also read the codes of the current frame warped to the trajectory's pose at
    #: the future frame's time (`explorevla_rl.world_model.warp`), for a camera (hfov deg, forward of the
    #: rear axle m, height m), e.g. `warp.SYNTHETIC_CAMERA`; None: the trajectory enters as poses only
    future_warp_camera: tuple[float, float, float] | None = None

    @property
    def input_state_dim(self) -> int:
        """Width of the state the model reads: the ego status, then the privileged agent features if used."""
        return self.state_dim + (schema.PRIVILEGED_AGENTS_DIM if self.privileged_agents else 0)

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
        if not isinstance(self.privileged_agents, bool):
            raise ValueError(
                f"ModelConfig.privileged_agents must be True or False, got {self.privileged_agents!r}"
            )
        if self.future_warp_camera is not None:
            camera = self.future_warp_camera
            if not isinstance(camera, tuple | list) or len(camera) != 3:
                raise ValueError(
                    "ModelConfig.future_warp_camera must be None or (hfov deg, forward m, height m), "
                    f"got {camera!r}"
                )
            self.future_warp_camera = (
                check_number("ModelConfig.future_warp_camera (hfov deg)", camera[0], gt=0, lt=180),
                check_number("ModelConfig.future_warp_camera (forward m)", camera[1]),
                check_number("ModelConfig.future_warp_camera (height m)", camera[2], gt=0),
            )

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

    Tokenizer: ``tokenizer_checkpoint``, a directory written by ``train-tokenizer`` (`save_tokenizer`),
    if given; its config must equal ``model.tokenizer`` (train it with the same preset). Otherwise, with
    ``pretrained_tokenizer`` and a tokenizer the package ships weights for (the fine preset,
    `explorevla_rl.world_model.pretrained`), those; otherwise one is trained first (``tokenizer_*``, saved
    under ``out/tokenizer``).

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
    pretrained_tokenizer: bool = True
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
    #: extra loss weight on the future tokens where a counterfactual's future differs from the logged one
    #: (`explorevla_rl.training.stage1.counterfactual_token_weights`); 0: the plain cross-entropy
    counterfactual_change_weight: float = 0.0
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
            counterfactual_change_weight=self.counterfactual_change_weight,
        )
        for name in ("tokenizer_steps", "pretrain_steps", "sft_steps", "calibration_scenes"):
            if getattr(self, name) < 0:
                raise ValueError(f"Stage1Config.{name} must be >= 0, got {getattr(self, name)}")
        self.counterfactual_speed_range = tuple(float(v) for v in self.counterfactual_speed_range)
        for bound, factor in zip(("low", "high"), self.counterfactual_speed_range):
            check_number(f"Stage1Config.counterfactual_speed_range ({bound})", factor, gt=0)
        check_number("Stage1Config.counterfactual_fraction", self.counterfactual_fraction, ge=0.0, le=1.0)
        if min(self.counterfactuals_per_scene, self.counterfactual_max_angle_rad,
               self.counterfactual_max_shift_m) < 0:
            raise ValueError(
                "Stage1Config.counterfactuals_per_scene, counterfactual_max_angle_rad and "
                "counterfactual_max_shift_m must be >= 0"
            )
        if self.pretrain_steps + self.sft_steps == 0:
            raise ValueError("Stage1Config needs pretrain_steps + sft_steps > 0")
        _non_negative("Stage1Config", rgb_loss_weight=self.rgb_loss_weight,
                      depth_loss_weight=self.depth_loss_weight)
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


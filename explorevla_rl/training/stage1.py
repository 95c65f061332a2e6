"""Stage 1 (imitation) of the unified model: tokenizer, pre-training, supervised fine-tuning, calibration.

Reads top to bottom:

1. load the train and test splits into memory; load the tokenizer (``tokenizer_checkpoint``, a
   ``train-tokenizer`` output whose config must equal the model's, or resumed, or the package's weights
   for the model's tokenizer: `explorevla_rl.world_model.pretrained`) or train one; tokenize every frame
   once;
2. pre-training (``pretrain_steps``): the ground-truth trajectory is the input, masked-token loss on the
   future RGB and depth tokens (cosine mask schedule); the plan head is not trained;
3. SFT (``sft_steps``): the same image loss plus the trajectory loss of the plan queries
   (Gaussian NLL + ``l1_weight`` x L1 in normalized units);
4. calibrate the `EntropyNormalizer` on train scenes (expert vs. perturbed trajectories), measure test
   metrics, save the final checkpoint.

Every ``checkpoint_every`` steps the model (``model.safetensors`` + ``config.json``) and the trainer state
(optimizer, scheduler, step: safetensors + JSON, no pickle, `stage1_checkpoint`) are written atomically, the
trainer state's manifest last; ``resume=True`` continues from them once the manifest vouches for all of
them. Losses go to ``OUT/logs/stage1/scalars/*.csv`` (TorchRL ``CSVLogger``).

Data parallel (``torchrun --nproc_per_node=W -m explorevla_rl.cli train-stage1 ...``): step s draws its
``batch_size`` rows and masks from the step's generator on every rank; rank r trains on its contiguous
share of the rows (``batch_size / W``) in `DistributedDataParallel`, whose gradient average is the whole
batch's gradient (`stage1_loss` with ``shard``). Rank 0 trains the tokenizer, renders the
counterfactuals, logs (losses averaged over ranks), writes checkpoints, calibrates and evaluates; every
rank loads what it wrote. W ranks end with the parameters of one process, up to float rounding.

Example:
    >>> from explorevla_rl.training.stage1 import Stage1Config, lr_factor
    >>> round(lr_factor(0, total=100, warmup=10), 2), round(lr_factor(100, total=100, warmup=10), 2)
    (0.1, 0.1)
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any
from unittest import mock

import torch
from torchrl.record.loggers import CSVLogger
from tqdm.auto import tqdm

from explorevla_rl import distributed
from explorevla_rl.distributed.functional import shard_bounds
from explorevla_rl.seeds import offset_seed
from explorevla_rl.training.stage1_checkpoint import (
    TRAINER_MANIFEST,
    has_trainer_state,
    read_trainer_state,
    write_trainer_state,
)
from explorevla_rl.training.tokenizer_training import (
    fit_tokenizer,
    reconstruction_metrics,
    training_frames,
)
from explorevla_rl.world_model import functional as WF
from explorevla_rl.world_model.checkpoint import (
    CONFIG,
    load_checkpoint,
    load_tokenizer,
    read_extra,
    save_checkpoint,
    save_tokenizer,
)
from explorevla_rl.world_model.config import Stage1Config, check_tokenizer_config
from explorevla_rl.world_model.counterfactuals import counterfactual_trajectories, render_counterfactuals
from explorevla_rl.world_model.data import SceneArrays, TokenizedScenes, load_scene_arrays, tokenize_arrays
from explorevla_rl.world_model.entropy import prefix_entropy
from explorevla_rl.world_model.model import Prefix, UnifiedModel
from explorevla_rl.world_model.normalizer import EntropyNormalizer
from explorevla_rl.world_model.perturbations import (
    direction_change,
    sample_direction_angles,
    sample_speed_factors,
    speed_change,
)
from explorevla_rl.world_model.pretrained import pretrained_tokenizer_dir
from explorevla_rl.world_model.tokenizer import ImageTokenizer
from explorevla_rl.world_model.warp import warped_codes

__all__ = [
    "Stage1Config",
    "calibrate_normalizer",
    "counterfactual_token_weights",
    "evaluate_stage1",
    "lr_factor",
    "stage1_loss",
    "train_stage1",
]

TRAINER_STATE = TRAINER_MANIFEST
COUNTERFACTUALS = "counterfactuals.pt"


def _batch_prefix(model: UnifiedModel, batch: TokenizedScenes) -> Prefix:
    """``model.prefix`` of a batch, with its current frame for a model that warps it for the future."""
    if model.warps_future:
        return model.prefix(batch.frame_codes, batch.state, batch.command, current_image=batch.current_image)
    return model.prefix(batch.frame_codes, batch.state, batch.command)


def lr_factor(step: int, *, total: int, warmup: int) -> float:
    """Linear warm-up to 1 over ``warmup`` steps, then cosine decay to 0.1 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(total - warmup, 1))
    return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * progress))


def stage1_loss(
    model: UnifiedModel,
    batch: TokenizedScenes,
    *,
    train_trajectory: bool,
    generator: torch.Generator,
    world_trajectory: torch.Tensor | None = None,
    traj_loss_weight: float = 1.0,
    image_loss_weight: float = 1.0,
    rgb_loss_weight: float = 1.0,
    depth_loss_weight: float = 1.0,
    l1_weight: float = 1.0,
    image_rows: int | None = None,
    shard: tuple[int, int] = (0, 1),
    token_weights: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> dict[str, torch.Tensor]:
    """Stage-1 loss of one batch (``loss`` plus detached diagnostics).

    The image loss is Show-o's masked-token cross-entropy: per row a time t ~ U(0, 1), mask ratio
    cos(pi t / 2) of the future RGB and of the future depth tokens, loss on the masked positions only, with
    the ground-truth trajectory as input (or ``world_trajectory`` [R, P, 3], the trajectory whose future
    ``batch.future_rgb/future_depth`` hold, e.g. a counterfactual). With ``train_trajectory`` the plan
    head's Gaussian NLL and L1 against ``batch.expert`` (coordinates divided by
    ``ModelConfig.pose_scale``) are added. The image loss is ``(rgb_loss_weight * RGB + depth_loss_weight
    * depth) / 2``; with no image loss at all (every weight 0) the future frames are not run.
    ``image_rows``: only the first so many rows of the batch carry the image loss (the trajectory loss
    still uses every row; the future frames run for those rows only); ``None``: all.
    ``token_weights``: per-token weights ``([R, M], [R, M])`` of the RGB and depth cross-entropies (a
    weighted mean over the masked positions), e.g. `counterfactual_token_weights`; ``None``: all 1.

    ``shard=(rank, world_size)``: the masks are drawn for the whole batch (so every rank draws what one
    process draws) and the loss is computed on rank ``rank``'s contiguous share of the rows, scaled so that
    the mean over ranks (`DistributedDataParallel`'s gradient average) is the whole batch's loss: the
    token losses are divided by the whole batch's number of masked tokens. ``(0, 1)``: the whole batch.

    Shapes:
        batch [R] -> scalars; with ``shard`` R must be divisible by ``world_size``
    """
    R, M, K = len(batch), model.tokens_per_frame, model.mask_id
    rank, world_size = shard
    device = batch.frame_codes.device
    generation = image_loss_weight > 0 and (rgb_loss_weight > 0 or depth_loss_weight > 0)
    if not generation:
        if not train_trajectory:
            raise ValueError("stage1_loss with no image loss (weights 0) needs train_trajectory=True")
        if world_size > 1:
            start, stop = shard_bounds(R, rank=rank, world_size=world_size, what="stage-1 batch rows")
            batch = batch.select(torch.arange(start, stop, device=device))
        prefix = _batch_prefix(model, batch)
        out = _trajectory_loss(model, prefix, batch, traj_loss_weight=traj_loss_weight, l1_weight=l1_weight)
        out["loss"] = out.pop("traj_loss")
        return out
    ratio = WF.cosine_mask_ratio(torch.rand(R, generator=generator)).to(device)
    mask_rgb = WF.random_token_mask(R, M, ratio=ratio, generator=generator, device=device)
    mask_depth = WF.random_token_mask(R, M, ratio=ratio, generator=generator, device=device)
    imaged = torch.arange(R, device=device) < (R if image_rows is None else image_rows)  # [R]
    mask_rgb, mask_depth = mask_rgb & imaged[:, None], mask_depth & imaged[:, None]
    if token_weights is None:
        weight_rgb = weight_depth = torch.ones(R, M, device=device)
    else:
        weight_rgb, weight_depth = (w.to(device).float() for w in token_weights)  # [R, M] each
    rgb_scale = depth_scale = 1.0
    if world_size > 1:
        start, stop = shard_bounds(R, rank=rank, world_size=world_size, what="stage-1 batch rows")
        rgb_scale = world_size * _count_share(mask_rgb * weight_rgb, start, stop)
        depth_scale = world_size * _count_share(mask_depth * weight_depth, start, stop)
        mine = torch.arange(start, stop, device=device)
        batch, mask_rgb, mask_depth = batch.select(mine), mask_rgb[start:stop], mask_depth[start:stop]
        weight_rgb, weight_depth = weight_rgb[start:stop], weight_depth[start:stop]
        imaged = imaged[start:stop]
        world_trajectory = None if world_trajectory is None else world_trajectory[start:stop]
    prefix = _batch_prefix(model, batch)
    rows = imaged.nonzero()[:, 0]  # this share's rows with the image loss
    trajectory = batch.expert if world_trajectory is None else world_trajectory
    warp_codes = batch.warp_codes  # [R, M], cached along ``trajectory``, or None
    if len(rows) < len(batch):
        image_prefix = prefix.select(rows)
        target_rgb, target_depth = batch.future_rgb[rows], batch.future_depth[rows]
        mask_rgb, mask_depth, trajectory = mask_rgb[rows], mask_depth[rows], trajectory[rows]
        weight_rgb, weight_depth = weight_rgb[rows], weight_depth[rows]
        warp_codes = None if warp_codes is None else warp_codes[rows]
    else:
        image_prefix, target_rgb, target_depth = prefix, batch.future_rgb, batch.future_depth
    if len(rows):
        rgb_logits, depth_logits = model.future_logits_from_prefix(
            image_prefix,
            trajectory[:, None],
            torch.where(mask_rgb, K, target_rgb)[:, None],
            torch.where(mask_depth, K, target_depth)[:, None],
            warp_codes=None if warp_codes is None else warp_codes[:, None],
        )  # [r, 1, M, K]
        rgb_loss = WF.masked_token_loss(rgb_logits[:, 0], target_rgb, mask_rgb, weight_rgb) * rgb_scale
        depth_loss = WF.masked_token_loss(depth_logits[:, 0], target_depth, mask_depth,
                                          weight_depth) * depth_scale
    else:  # a rank whose share has no image rows
        rgb_loss = depth_loss = torch.zeros((), device=device)
    image_loss = 0.5 * (rgb_loss_weight * rgb_loss + depth_loss_weight * depth_loss)
    out = {
        "rgb_loss": rgb_loss.detach(),
        "depth_loss": depth_loss.detach(),
        "image_loss": image_loss.detach(),
    }
    loss = image_loss_weight * image_loss
    if train_trajectory:
        traj = _trajectory_loss(model, prefix, batch, traj_loss_weight=traj_loss_weight, l1_weight=l1_weight)
        loss = loss + traj.pop("traj_loss")
        out.update(traj)
    out["loss"] = loss
    return out


def _trajectory_loss(
    model: UnifiedModel, prefix: Prefix, batch: TokenizedScenes, *, traj_loss_weight: float, l1_weight: float
) -> dict[str, torch.Tensor]:
    """The plan head's weighted loss (``traj_loss``, with its gradient) and detached diagnostics."""
    loc, log_std = model.plan_from_prefix(prefix)
    nll = WF.gaussian_nll(loc, log_std, batch.expert)
    l1 = ((loc - batch.expert).abs() / model.pose_scale).mean()
    return {
        "traj_loss": traj_loss_weight * (nll + l1_weight * l1),
        "traj_nll": nll.detach(),
        "traj_l1": l1.detach(),
        "plan_ade_m": (loc - batch.expert)[..., :2].norm(dim=-1).mean().detach(),
    }


@contextlib.contextmanager
def _lfq_local_statistics() -> Iterator[None]:
    """Fit the tokenizer with LFQ's cross-process averaging off (rank 0 fits it alone).

    vector-quantize-pytorch 1.34's LFQ, when ``torch.distributed`` is initialised, averages its batch code
    distribution with ``torch.distributed.nn.all_reduce`` but discards that function's (out-of-place)
    result and divides its own distribution by the world size, so its entropy loss would be wrong under
    torchrun, and one rank calling it alone would wait forever for the others.
    """
    from vector_quantize_pytorch import lookup_free_quantization

    with mock.patch.object(lookup_free_quantization, "is_distributed", lambda: False):
        yield


def _count_share(mask: torch.Tensor, start: int, stop: int) -> torch.Tensor:
    """Masked tokens (or their weights: ``mask * weight``) of rows ``[start, stop)`` over those of the whole
    batch (1 when none is masked)."""
    share = mask[start:stop].sum().clamp(min=1).double()
    return (share / mask.sum().clamp(min=1).double()).float()


class _Stage1Objective(torch.nn.Module):
    """`stage1_loss` as a module's forward (what `DistributedDataParallel` wraps)."""

    def __init__(self, model: UnifiedModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: TokenizedScenes, **kwargs: Any) -> dict[str, torch.Tensor]:
        return stage1_loss(self.model, batch, **kwargs)


@torch.no_grad()
def calibrate_normalizer(
    model: UnifiedModel, data: TokenizedScenes, *, seed: int = 0, chunk: int = 32
) -> tuple[EntropyNormalizer, EntropyNormalizer, dict[str, float]]:
    """Global bounds: low from expert entropies, high from perturbed ones (a speed and a direction change
    per scene). Returns the normalizer of `token_entropy` (signal ``"entropy"``), that of `entropy_gain`
    (signal ``"entropy_gain"``: the same candidates minus the entropy of the model's own plan) and
    summary statistics."""
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    n = len(data)
    factors = sample_speed_factors((n,), generator=gen)
    angles = sample_direction_angles((n,), generator=gen)
    expert = data.expert.double()
    candidates = torch.stack(
        [expert, speed_change(expert, factors), direction_change(expert, angles)], 1
    ).float()
    entropies, plan_entropies = [], []
    for start in range(0, n, chunk):
        rows = torch.arange(start, min(start + chunk, n))
        part = data.select(rows)
        prefix = _batch_prefix(model, part)
        plan, _ = model.plan_from_prefix(prefix)  # [R, P, 3]
        cand = torch.cat([plan[:, None], candidates[rows].to(plan.device)], dim=1)  # [R, 4, P, 3]
        h_part = prefix_entropy(model, prefix, cand).cpu()
        plan_entropies.append(h_part[:, 0])
        entropies.append(h_part[:, 1:])
    h = torch.cat(entropies)  # [n, 3]
    gain = h - torch.cat(plan_entropies)[:, None]  # [n, 3]
    norm = EntropyNormalizer(signal="entropy")
    norm.calibrate(h[:, 0], h[:, 1:], strict=False)
    gain_norm = EntropyNormalizer(signal="entropy_gain")
    gain_norm.calibrate(gain[:, 0], gain[:, 1:], strict=False)
    stats = {
        "calib_gain_expert": float(gain[:, 0].mean()),
        "calib_gain_speed": float(gain[:, 1].mean()),
        "calib_gain_direction": float(gain[:, 2].mean()),
        "calib_gain_low": gain_norm.low,
        "calib_gain_high": gain_norm.high,
        "calib_entropy_expert": float(h[:, 0].mean()),
        "calib_entropy_speed": float(h[:, 1].mean()),
        "calib_entropy_direction": float(h[:, 2].mean()),
        "calib_low": norm.low,
        "calib_high": norm.high,
    }
    return norm, gain_norm, stats


@torch.no_grad()
def evaluate_stage1(model: UnifiedModel, data: TokenizedScenes, *, chunk: int = 32) -> dict[str, float]:
    """Test metrics: single-pass (all masked) cross-entropy and token accuracy of the future frames given
    the expert trajectory, and the plan's average displacement error."""
    model.eval()
    ce, acc, ade, n = 0.0, 0.0, 0.0, 0
    for start in range(0, len(data), chunk):
        part = data.select(torch.arange(start, min(start + chunk, len(data))))
        prefix = _batch_prefix(model, part)
        rgb, depth = model.future_logits_from_prefix(prefix, part.expert[:, None])
        logits = torch.cat([rgb[:, 0], depth[:, 0]], dim=1)  # [R, 2M, K]
        target = torch.cat([part.future_rgb, part.future_depth], dim=1)
        ce += float(
            torch.nn.functional.cross_entropy(logits.flatten(0, 1), target.flatten(), reduction="sum")
        )
        acc += float((logits.argmax(-1) == target).float().sum())
        loc, _ = model.plan_from_prefix(prefix)
        ade += float((loc - part.expert)[..., :2].norm(dim=-1).mean(-1).sum())
        n += len(part)
    tokens = n * 2 * model.tokens_per_frame
    return {"test_future_ce": ce / tokens, "test_future_token_acc": acc / tokens, "test_plan_ade_m": ade / n}


def _counterfactual_tokens(
    config: Stage1Config, tokenizer: ImageTokenizer, train: SceneArrays, scenes: Sequence | None
) -> dict[str, torch.Tensor]:
    """Render and tokenize ``counterfactuals_per_scene`` futures per train scene (cached in OUT), and for a
    warping model (``ModelConfig.future_warp_camera``) the current frames warped along them (``"warp"``).

    Shapes:
        -> {"trajectory": [N, k, P, 3], "rgb": [N, k, M], "depth": [N, k, M], "warp": [N, k, M]}
    """
    cache = config.out / COUNTERFACTUALS
    camera = config.model.future_warp_camera
    device = next(tokenizer.parameters()).device
    if config.resume and cache.is_file():
        out = torch.load(cache, weights_only=True)
        if camera is None or "warp" in out:
            return out
        out["warp"] = _counterfactual_warp_codes(tokenizer, train, out["trajectory"], camera, device)
        _save_atomic(out, cache)
        return out
    if scenes is None:
        from explorevla_rl.scenes import SceneDataset

        ds = SceneDataset(config.scenes, split="train")
        scenes = [ds[int(i)] for i in train.indices]
    gen = torch.Generator().manual_seed(config.seed + 17)
    traj = counterfactual_trajectories(
        train.expert,
        per_scene=config.counterfactuals_per_scene,
        speed_range=config.counterfactual_speed_range,
        max_angle_rad=config.counterfactual_max_angle_rad,
        max_shift_m=config.counterfactual_max_shift_m,
        generator=gen,
    )
    rgb, depth = render_counterfactuals(scenes, traj)  # [N, k, 3, H, W], [N, k, H, W]
    with torch.no_grad():
        n, k = traj.shape[:2]
        rgb_codes = torch.cat([tokenizer.encode_rgb(c.to(device)).cpu() for c in rgb.flatten(0, 1).split(64)])
        depth_codes = torch.cat(
            [tokenizer.encode_depth(c.to(device)).cpu() for c in depth.flatten(0, 1).split(64)]
        )
    out = {"trajectory": traj.float(), "rgb": rgb_codes.view(n, k, -1), "depth": depth_codes.view(n, k, -1)}
    if camera is not None:
        out["warp"] = _counterfactual_warp_codes(tokenizer, train, out["trajectory"], camera, device)
    _save_atomic(out, cache)
    return out


def _counterfactual_warp_codes(
    tokenizer: ImageTokenizer,
    train: SceneArrays,
    trajectories: torch.Tensor,
    camera: tuple[float, float, float],
    device: torch.device,
) -> torch.Tensor:
    """The current frames warped along their counterfactual trajectories, tokenized.
    Shapes: trajectories [N, k, P, 3] -> [N, k, M]."""
    parts = []
    for start in range(0, len(train), 64):
        sl = slice(start, start + 64)
        image = train.image[sl, -1].to(device)
        parts.append(warped_codes(tokenizer, image, trajectories[sl].to(device), camera=camera).cpu())
    return torch.cat(parts)


def _save_atomic(value: dict[str, torch.Tensor], path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(value, tmp)
    os.replace(tmp, path)


def _mix_counterfactuals(
    batch: TokenizedScenes,
    rows: torch.Tensor,
    cf: dict[str, torch.Tensor] | None,
    fraction: float,
    generator: torch.Generator,
) -> tuple[TokenizedScenes, torch.Tensor]:
    """Swap a ``fraction`` of the rows' future targets for a random counterfactual of the same scene."""
    if cf is None or fraction == 0.0:
        return batch, batch.expert
    R, k = len(batch), cf["trajectory"].shape[1]
    use = torch.rand(R, generator=generator) < fraction  # [R]
    pick = torch.randint(0, k, (R,), generator=generator)
    src = rows.cpu()
    device = batch.frame_codes.device
    use_d = use.to(device)
    traj = torch.where(use_d[:, None, None], cf["trajectory"][src, pick].to(device), batch.expert)
    rgb = torch.where(use_d[:, None], cf["rgb"][src, pick].to(device), batch.future_rgb)
    depth = torch.where(use_d[:, None], cf["depth"][src, pick].to(device), batch.future_depth)
    mixed = TokenizedScenes(
        frame_codes=batch.frame_codes,
        future_rgb=rgb,
        future_depth=depth,
        state=batch.state,
        command=batch.command,
        expert=batch.expert,
        current_image=batch.current_image,
        warp_codes=None if batch.warp_codes is None else torch.where(
            use_d[:, None], cf["warp"][src, pick].to(device), batch.warp_codes),
    )
    return mixed, traj


def counterfactual_token_weights(
    mixed: TokenizedScenes, logged: TokenizedScenes, change_weight: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-token loss weights that pay for what a trajectory changes: ``1 + change_weight`` where a row's
    future target (``mixed``, e.g. a counterfactual's) differs from the logged future of the same scene
    (``logged``), 1 elsewhere (every token of a row that kept its logged future).

    The tokens that differ are the ones a world model can only get from the trajectory input, so the
    loss pays most for them. On the synthetic world a counterfactual flips most tokens anyway (LFQ codes
    change with small image shifts), so the weight is barely selective there and did not make the
    predictions follow speed changes (`benchmarks/results/world_model.md`).

    Shapes:
        mixed, logged [R] -> rgb, depth weights [R, M]
    """
    rgb = 1.0 + change_weight * (mixed.future_rgb != logged.future_rgb).float()  # [R, M]
    depth = 1.0 + change_weight * (mixed.future_depth != logged.future_depth).float()
    return rgb, depth


def train_stage1(
    config: Stage1Config,
    *,
    train_arrays: SceneArrays | None = None,
    test_arrays: SceneArrays | None = None,
    train_scenes: Sequence | None = None,
    backend: str = "auto",
) -> Path:
    """Run stage 1 end to end (or resume it); returns the checkpoint directory ``config.out``.

    The train/test splits are read from ``config.scenes`` unless given as ``train_arrays``/``test_arrays``
    (``train_scenes``: the matching unbatched scenes, for rendering counterfactual futures). Under
    ``torchrun`` (``WORLD_SIZE > 1``) the ranks train together (module docstring); ``backend``:
    ``"auto"`` (NCCL on CUDA, gloo on CPU), ``"gloo"`` or ``"nccl"``.
    """
    device = torch.device(config.device)
    with distributed.distributed_session(backend=backend, device=device) as dist_info:
        shard_bounds(config.batch_size, rank=dist_info.rank, world_size=dist_info.world_size,
                     what="Stage1Config.batch_size rows")
        return _train_stage1(config, dist_info, distributed.rank_device(device, dist_info.local_rank),
                             train_arrays=train_arrays, test_arrays=test_arrays, train_scenes=train_scenes)


def _train_stage1(
    config: Stage1Config,
    dist_info: distributed.DistInfo,
    device: torch.device,
    *,
    train_arrays: SceneArrays | None,
    test_arrays: SceneArrays | None,
    train_scenes: Sequence | None,
) -> Path:
    out, main, world = config.out, dist_info.is_main, dist_info.world_size
    given = None  # a given tokenizer is read and checked first: a mismatch is refused before any work
    if config.tokenizer_checkpoint is not None:
        given = load_tokenizer(config.tokenizer_checkpoint, device=device)
        check_tokenizer_config(given.config, config.model.tokenizer, source=config.tokenizer_checkpoint)
    # the package's weights for this tokenizer, if it ships any (world_model/pretrained.py)
    shipped = pretrained_tokenizer_dir(config.model.tokenizer) if config.pretrained_tokenizer else None
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    logger = CSVLogger(exp_name="stage1", log_dir=str(out / "logs")) if main else None
    train = load_scene_arrays(config.scenes, split="train") if train_arrays is None else train_arrays
    test = load_scene_arrays(config.scenes, split="test") if test_arrays is None else test_arrays
    mc = config.model
    if tuple(train.image.shape[-2:]) != mc.tokenizer.image_hw or train.image.shape[1] < mc.num_frames:
        raise ValueError(
            f"scenes in {config.scenes} have frames {tuple(train.image.shape[1:])}, the model config "
            f"expects at least {mc.num_frames} frames of {mc.tokenizer.image_hw}: set ModelConfig.num_frames "
            "and TokenizerConfig.image_hw to match the dataset"
        )
    # the model reads the latest num_frames frames of each observation; scenes may hold more
    train, test = train.latest_frames(mc.num_frames), test.latest_frames(mc.num_frames)

    # 1. tokenizer --------------------------------------------------------------------------------
    tok_dir = out / "tokenizer"
    # rank 0's view of OUT decides for every rank (rank 0 may be writing there while the others look)
    resume_tokenizer = distributed.broadcast_object(config.resume and (tok_dir / CONFIG).is_file())
    if given is not None:
        tokenizer, tokenizer_source = given, "given"
    elif resume_tokenizer:
        tokenizer, tokenizer_source = load_tokenizer(tok_dir, device=device), "trained"
    elif shipped is not None:
        tokenizer, tokenizer_source = load_tokenizer(shipped, device=device), "pretrained"
    elif main:  # rank 0 fits and saves the tokenizer; the others wait and load it
        rgb, depth = training_frames(train)
        with _lfq_local_statistics():
            tokenizer, history = fit_tokenizer(
                rgb,
                depth,
                mc.tokenizer,
                steps=config.tokenizer_steps,
                batch_size=config.tokenizer_batch_size,
                lr=config.tokenizer_lr,
                seed=config.seed,
                device=device,
                progress=config.progress,
            )
        for i, h in enumerate(history):
            if i % config.log_every == 0 or i == len(history) - 1:
                for k, v in h.items():
                    logger.log_scalar(f"tokenizer_{k}", v, step=i)
        t_rgb, t_depth = training_frames(test)
        save_tokenizer(
            tok_dir,
            tokenizer,
            extra={
                "steps": config.tokenizer_steps,
                "test": reconstruction_metrics(tokenizer, t_rgb, t_depth),
            },
        )
        distributed.barrier()
        tokenizer_source = "trained"
    else:
        distributed.barrier()
        tokenizer, tokenizer_source = load_tokenizer(tok_dir, device=device), "trained"
    check_tokenizer_config(tokenizer.config, mc.tokenizer, source=tok_dir)
    train_tokens = tokenize_arrays(tokenizer, train, privileged_agents=mc.privileged_agents,
                                   warp_camera=mc.future_warp_camera).to(device)
    cf = None
    if config.counterfactuals_per_scene > 0:  # rank 0 renders them into OUT; the others read them
        if main:
            cf = _counterfactual_tokens(config, tokenizer, train, train_scenes)
        distributed.barrier()
        if not main:
            cf = torch.load(config.out / COUNTERFACTUALS, weights_only=True)
    test_tokens = tokenize_arrays(tokenizer, test, privileged_agents=mc.privileged_agents).to(device)

    # 2.-3. pre-training and SFT -----------------------------------------------------------------------
    total = config.pretrain_steps + config.sft_steps
    if distributed.broadcast_object(config.resume and has_trainer_state(out) and (out / CONFIG).is_file()):
        trainer_state = read_trainer_state(out, map_location=device)  # verified before the model is read
        model, _ = load_checkpoint(out, device=device)
    else:
        model, trainer_state = UnifiedModel(mc, tokenizer=tokenizer).to(device), None
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay, betas=(0.9, 0.98))
    warmup = max(1, min(50, total // 10))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, total=total, warmup=warmup))
    start = 0
    if trainer_state is not None:
        opt.load_state_dict(trainer_state["optimizer"])
        sched.load_state_dict(trainer_state["scheduler"])
        start = int(trainer_state["step"])
    objective = _Stage1Objective(model)
    if world > 1:
        objective = torch.nn.parallel.DistributedDataParallel(
            objective, find_unused_parameters=True, forward_sync_buffers=False
        )  # pre-training leaves the plan head unused

    def checkpoint(
        step: int,
        normalizer: EntropyNormalizer | None = None,
        others: dict[str, EntropyNormalizer] | None = None,
        **extra: Any,
    ) -> None:
        if main:
            save_checkpoint(
                out,
                model,
                normalizer,
                extra={"step": step, "total_steps": total, **extra},
                extra_normalizers=others,
            )
            write_trainer_state(out, step=step, optimizer=opt.state_dict(), scheduler=sched.state_dict())
        distributed.barrier()

    model.train()
    bar = tqdm(
        range(start, total), desc="stage1", initial=start, total=total, disable=not (config.progress and main)
    )
    t0 = time.perf_counter()
    for step in bar:
        gen = torch.Generator().manual_seed(offset_seed(config.seed, step))
        rows = torch.randint(0, len(train_tokens), (config.batch_size,), generator=gen).to(device)
        sft = step >= config.pretrain_steps
        logged = train_tokens.select(rows)
        batch, world_trajectory = _mix_counterfactuals(logged, rows, cf, config.counterfactual_fraction, gen)
        token_weights = None
        if cf is not None and config.counterfactual_change_weight > 0:
            token_weights = counterfactual_token_weights(batch, logged, config.counterfactual_change_weight)
        losses = objective(
            batch,
            train_trajectory=sft,
            generator=gen,
            world_trajectory=world_trajectory,
            traj_loss_weight=config.traj_loss_weight,
            image_loss_weight=config.image_loss_weight,
            rgb_loss_weight=config.rgb_loss_weight,
            depth_loss_weight=config.depth_loss_weight,
            l1_weight=config.l1_weight,
            image_rows=config.sft_image_rows if sft else None,
            shard=dist_info.shard,
            token_weights=token_weights,
        )
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()  # under DDP the gradients are averaged over the ranks here
        grad_norm = torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
        opt.step()
        sched.step()
        if step % config.log_every == 0 or step == total - 1:
            names = sorted(losses)
            values = torch.stack([losses[k].detach().double().reshape(()) for k in names])
            values = distributed.all_reduce(values) / world  # the whole batch's losses (mean over ranks)
            if logger is not None:
                for k, v in zip(names, values.tolist()):
                    logger.log_scalar(k, v, step=step)
                logger.log_scalar("grad_norm", float(grad_norm), step=step)
                logger.log_scalar("lr", sched.get_last_lr()[0], step=step)
                logger.log_scalar("phase_sft", float(sft), step=step)
            bar.set_postfix(phase="sft" if sft else "pretrain", loss=f"{values[names.index('loss')]:.3f}")
        if (step + 1) % config.checkpoint_every == 0 and step + 1 < total:
            checkpoint(step + 1, complete=False)
    train_seconds = time.perf_counter() - t0

    # 4. calibration, test metrics, final checkpoint (rank 0) ---------------------------------------
    if not main:
        distributed.barrier()  # the final checkpoint's
        model.eval()
        return out
    calib = train_tokens.select(
        torch.arange(min(config.calibration_scenes, len(train_tokens)), device=device)
    )
    normalizer, gain_normalizer, calib_stats = calibrate_normalizer(model, calib, seed=config.seed)
    metrics = evaluate_stage1(model, test_tokens)
    previous = read_extra(out) if (out / CONFIG).is_file() and start > 0 else {}
    checkpoint(
        total,
        normalizer,
        {"entropy_gain": gain_normalizer},
        complete=True,
        tokenizer_source=tokenizer_source,
        **metrics,
        **calib_stats,
        train_seconds=train_seconds + float(previous.get("train_seconds", 0.0)),
    )
    for k, v in {**metrics, **calib_stats}.items():
        logger.log_scalar(k, float(v), step=total)
    model.eval()
    return out

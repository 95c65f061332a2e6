"""Train the LFQ image tokenizer (RGB and depth) and measure its reconstruction quality.

Training frames are every past, current and future frame of the training scenes (and, for synthetic
scenes, futures rendered along counterfactual trajectories: `counterfactual_frames`); the loss is the
config's L1 / squared-error reconstruction plus LFQ's entropy and commitment terms
(`ImageTokenizer.loss`); AdamW with a cosine decay. Quality: PSNR of RGB (dB, images in [0, 1]) and
absolute relative error of depth over pixels whose true depth lies inside the tokenizer's depth range
(the far bound, the sky, excluded).

Example:
    >>> import torch
    >>> from explorevla_rl.world_model.config import TokenizerConfig
    >>> from explorevla_rl.training.tokenizer_training import fit_tokenizer
    >>> images = torch.randint(0, 255, (4, 3, 16, 16), dtype=torch.uint8)
    >>> depth = torch.rand(4, 16, 16) * 20 + 1
    >>> tiny = TokenizerConfig(image_hw=(16, 16), downsample=8, codebook_size=16)
    >>> tok, history = fit_tokenizer(images, depth, tiny,
    ...                              steps=2, batch_size=2, progress=False)
    >>> len(history), sorted(history[0])
    (2, ['l1_depth', 'l1_rgb', 'lfq_aux', 'loss', 'mse_depth', 'mse_rgb'])
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tqdm.auto import tqdm

from explorevla_rl.world_model.config import TokenizerConfig
from explorevla_rl.world_model.data import SceneArrays
from explorevla_rl.world_model.tokenizer import ImageTokenizer

__all__ = ["counterfactual_frames", "fit_tokenizer", "reconstruction_metrics", "training_frames"]


def training_frames(arrays: SceneArrays) -> tuple[torch.Tensor, torch.Tensor]:
    """All frames of the scenes. Shapes: -> rgb uint8 [N*(T+2), 3, H, W], depth_m [N*(T+2), H, W]."""
    rgb = torch.cat([arrays.image.flatten(0, 1), arrays.future_image])
    depth = torch.cat([arrays.depth_m.flatten(0, 1), arrays.future_depth_m])
    return rgb, depth


def counterfactual_frames(
    scenes: Sequence,
    *,
    per_scene: int,
    seed: int = 0,
    speed_range: tuple[float, float] = (0.4, 1.8),
    max_angle_rad: float = math.radians(20.0),
    max_shift_m: float = 2.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Futures of synthetic scenes along counterfactual trajectories (speed, heading and lateral changes
    of the expert's, `counterfactuals.counterfactual_trajectories`), so that the tokenizer also sees views
    the logs never show (turned off the road, beside the lane).

    Shapes:
        len(scenes) = N unbatched scenes -> rgb uint8 [N * per_scene, 3, H, W], depth_m [N * per_scene, H, W]
    """
    from explorevla_rl.world_model.counterfactuals import counterfactual_trajectories, render_counterfactuals

    expert = torch.stack([s.expert_poses.float() for s in scenes])  # [N, P, 3]
    traj = counterfactual_trajectories(
        expert,
        per_scene=per_scene,
        speed_range=speed_range,
        max_angle_rad=max_angle_rad,
        max_shift_m=max_shift_m,
        generator=torch.Generator().manual_seed(seed),
    )
    rgb, depth = render_counterfactuals(scenes, traj)  # [N, k, 3, H, W], [N, k, H, W]
    return rgb.flatten(0, 1), depth.flatten(0, 1)


def fit_tokenizer(
    images: torch.Tensor,
    depth_m: torch.Tensor,
    config: TokenizerConfig,
    *,
    steps: int,
    batch_size: int = 16,
    lr: float = 2e-3,
    seed: int = 0,
    device: torch.device | str = "cpu",
    progress: bool = True,
    tokenizer: ImageTokenizer | None = None,
    checkpoint_every: int = 0,
    on_checkpoint: Callable[[int, ImageTokenizer], None] | None = None,
) -> tuple[ImageTokenizer, list[dict[str, float]]]:
    """Train (or continue training) a tokenizer; returns it in eval mode and the per-step losses.

    Every ``checkpoint_every`` steps (0: never) ``on_checkpoint(step, tokenizer)`` is called with the
    tokenizer in eval mode (training continues after it).

    Shapes:
        images uint8 [N, 3, H, W], depth_m [N, H, W]
    """
    if images.shape[0] != depth_m.shape[0] or images.shape[0] == 0:
        raise ValueError(
            f"fit_tokenizer needs as many depth maps as images (> 0), got {images.shape[0]} images "
            f"and {depth_m.shape[0]} depth maps"
        )
    torch.manual_seed(seed)
    tok = (ImageTokenizer(config) if tokenizer is None else tokenizer).to(device).train()
    opt = torch.optim.AdamW(tok.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt,
        lambda s: min(1.0, (s + 1) / 20) * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * s / max(steps, 1)))),
    )
    gen = torch.Generator().manual_seed(seed)
    history: list[dict[str, float]] = []
    bar = tqdm(range(steps), desc="tokenizer", disable=not progress)
    for _ in bar:
        rows = torch.randint(0, images.shape[0], (batch_size,), generator=gen)
        out = tok.loss(images[rows].to(device), depth_m[rows].to(device))
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(tok.parameters(), 1.0)
        opt.step()
        sched.step()
        history.append({k: float(v.detach()) for k, v in out.items()})
        bar.set_postfix(l1_rgb=f"{history[-1]['l1_rgb']:.3f}", l1_depth=f"{history[-1]['l1_depth']:.3f}")
        step = len(history)
        if checkpoint_every and on_checkpoint is not None and step % checkpoint_every == 0 and step < steps:
            on_checkpoint(step, tok.eval())
            tok.train()
    return tok.eval(), history


@torch.no_grad()
def reconstruction_metrics(
    tokenizer: ImageTokenizer, images: torch.Tensor, depth_m: torch.Tensor, *, chunk: int = 64
) -> dict[str, float]:
    """PSNR (dB) of RGB and AbsRel of depth after encode -> decode, plus the codebook usage.

    Shapes:
        images uint8 [N, 3, H, W], depth_m [N, H, W]
    """
    tokenizer.eval()
    device = next(tokenizer.parameters()).device
    c = tokenizer.config
    psnr, absrel_sum, absrel_count, used = [], 0.0, 0, set()
    for start in range(0, images.shape[0], chunk):
        img, d = images[start : start + chunk].to(device), depth_m[start : start + chunk].to(device).float()
        codes = tokenizer.encode_rgb(img)
        used.update(codes.unique().tolist())
        rec = tokenizer.decode_rgb(codes)
        mse = (rec - img.float() / 255.0).square().flatten(1).mean(-1).clamp(min=1e-10)
        psnr.append(10.0 * torch.log10(1.0 / mse))
        d_hat = tokenizer.decode_depth(tokenizer.encode_depth(d))
        valid = (d >= c.depth_min_m) & (d < c.depth_max_m)  # the sky sits at the far bound
        absrel_sum += float(((d_hat - d).abs() / d.clamp(min=1e-6))[valid].sum())
        absrel_count += int(valid.sum())
    return {
        "psnr_rgb_db": float(torch.cat(psnr).mean()),
        "absrel_depth": absrel_sum / max(absrel_count, 1),
        "rgb_codes_used": len(used),
        "codebook_size": c.codebook_size,
        "num_frames": int(images.shape[0]),
    }

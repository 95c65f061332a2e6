"""Pure maths of the world model: the cosine mask schedule, random masking, categorical entropy, losses.

No state, no modules: everything takes tensors and returns tensors.

Example:
    >>> import math, torch
    >>> from explorevla_rl.world_model import functional as F
    >>> float(F.cosine_mask_ratio(torch.tensor(0.0))), round(float(F.cosine_mask_ratio(torch.tensor(1.0))), 6)
    (1.0, 0.0)
    >>> h = F.categorical_entropy(torch.zeros(2, 256))
    >>> torch.allclose(h, torch.full((2,), math.log(256)))
    True
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "agent_error_sums",
    "categorical_entropy",
    "cosine_mask_ratio",
    "edge_map",
    "gaussian_nll",
    "image_mse",
    "log_normalize_depth",
    "log_unnormalize_depth",
    "masked_token_loss",
    "psnr_db",
    "random_token_mask",
]


def cosine_mask_ratio(t: torch.Tensor) -> torch.Tensor:
    """Show-o / MaskGIT cosine schedule: the fraction of tokens masked at time ``t`` in [0, 1].

    Shapes:
        t [...] -> [...] (cos(pi t / 2): 1 at t = 0, 0 at t = 1)
    """
    return torch.cos(0.5 * math.pi * t)


def random_token_mask(
    num_rows: int,
    num_tokens: int,
    *,
    ratio: torch.Tensor,
    generator: torch.Generator | None = None,
    device: torch.device | None = None,
) -> torch.Tensor:
    """Mask ``round(num_tokens * ratio)`` (at least 1) uniformly chosen positions per row.

    Shapes:
        ratio [R] (fraction per row) -> bool [R, num_tokens] (True = masked)
    """
    device = ratio.device if device is None else device
    count = torch.clamp(
        torch.round(num_tokens * ratio.to(device).float()), min=1, max=num_tokens
    ).long()  # [R]
    scores = torch.rand(num_rows, num_tokens, generator=generator).to(device)
    rank = scores.argsort(dim=-1).argsort(dim=-1)  # [R, M]: the rank of each position's random score
    return rank < count[:, None]


def categorical_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Entropy in nats of the categorical distributions ``softmax(logits)`` over the last axis.

    Computed in float32 as ``logsumexp(z) - sum(softmax(z) * z)``; lies in ``[0, log K]``.

    Shapes:
        logits [..., K] -> [...]
    """
    z = logits.float()
    log_p = torch.log_softmax(z, dim=-1)
    return -(log_p.exp() * log_p).sum(dim=-1)


def masked_token_loss(logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor,
                      weight: torch.Tensor | None = None) -> torch.Tensor:
    """Mean cross-entropy over the masked positions (Show-o's t2i loss: no shift, masked positions only);
    with ``weight``, the weighted mean over them (``sum(w ce) / sum(w)`` on the masked positions).

    Shapes:
        logits [R, M, K], targets int64 [R, M], mask bool [R, M], weight [R, M] or None -> scalar
    """
    ce = torch.nn.functional.cross_entropy(logits.flatten(0, 1).float(), targets.flatten(), reduction="none")
    w = mask.flatten().float() if weight is None else mask.flatten().float() * weight.flatten().float()
    return (ce * w).sum() / w.sum().clamp(min=1.0)


def gaussian_nll(loc: torch.Tensor, log_std: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean negative log-likelihood of ``target`` under independent Normals (per element, in nats).

    Shapes:
        loc, log_std, target [..., P, 3] -> scalar
    """
    z = (target - loc) * torch.exp(-log_std)
    return (0.5 * z.square() + log_std + 0.5 * math.log(2 * math.pi)).mean()


def log_normalize_depth(depth_m: torch.Tensor, *, depth_min_m: float, depth_max_m: float) -> torch.Tensor:
    """Metric depth to [-1, 1]: ``2 (ln d - ln d_min) / (ln d_max - ln d_min) - 1`` after clipping.

    Shapes:
        depth_m [...] -> [...]
    """
    d = depth_m.float().clamp(depth_min_m, depth_max_m)
    lo, hi = math.log(depth_min_m), math.log(depth_max_m)
    return 2.0 * (torch.log(d) - lo) / (hi - lo) - 1.0


def log_unnormalize_depth(value: torch.Tensor, *, depth_min_m: float, depth_max_m: float) -> torch.Tensor:
    """Inverse of `log_normalize_depth` (values outside [-1, 1] are clipped first).

    Shapes:
        value [...] -> depth_m [...]
    """
    lo, hi = math.log(depth_min_m), math.log(depth_max_m)
    return torch.exp((value.float().clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo) + lo)


def edge_map(image: torch.Tensor) -> torch.Tensor:
    """Where an image has edges: the largest absolute difference to a horizontal or vertical neighbour,
    over the channels, halved (so images in [-1, 1] give values in [0, 1]).

    Both pixels of a differing pair are marked, so a one-pixel lane marking is an edge on its own pixels
    and on its neighbours'. Flat areas are 0; the map weights a reconstruction loss towards the small,
    high-contrast structures (markings, distant agents) that a plain mean spends few pixels on.

    Shapes:
        image [N, C, H, W] -> [N, 1, H, W]
    """
    dx = (image[..., :, 1:] - image[..., :, :-1]).abs().amax(1, keepdim=True)  # [N, 1, H, W-1]
    dy = (image[..., 1:, :] - image[..., :-1, :]).abs().amax(1, keepdim=True)  # [N, 1, H-1, W]
    edges = torch.zeros_like(image[:, :1])
    edges[..., :, 1:] = dx
    edges[..., :, :-1] = torch.maximum(edges[..., :, :-1], dx)
    edges[..., 1:, :] = torch.maximum(edges[..., 1:, :], dy)
    edges[..., :-1, :] = torch.maximum(edges[..., :-1, :], dy)
    return 0.5 * edges


def image_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error of each image over its channels and pixels.

    Shapes:
        pred, target [..., C, H, W] (broadcastable) -> [...]
    """
    return (pred.float() - target.float()).square().flatten(-3).mean(-1)


def psnr_db(pred: torch.Tensor, target: torch.Tensor, *, peak: float = 1.0) -> torch.Tensor:
    """Peak signal-to-noise ratio of each image (dB; the MSE is floored at 1e-10).

    Shapes:
        pred, target [N, ...] (same shape, values in [0, peak]) -> [N]
    """
    mse = (pred.float() - target.float()).square().flatten(1).mean(-1).clamp(min=1e-10)
    return 10.0 * torch.log10(peak**2 / mse)


def agent_error_sums(
    pred: torch.Tensor, target: torch.Tensor, background: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Absolute errors summed over the agents' pixels: of ``pred`` and of ``background`` (the same image
    with the agents left out, i.e. painted with what surrounds them), both against ``target``.

    Their ratio is the agent error ratio: 1 when the agents vanished from ``pred``, 0 when they are
    reproduced exactly. Summing first lets callers pool the ratio over many images.

    Shapes:
        pred, target, background [N, C, H, W] or [N, H, W]; mask bool [N, H, W] -> two scalars
    """
    m = mask if pred.ndim == mask.ndim else mask[:, None].expand_as(pred)
    err = (pred.float() - target.float()).abs()
    ref = (background.float() - target.float()).abs()
    return err[m].sum(), ref[m].sum()

"""Token entropy of the world model's future frames given a candidate trajectory: the raw exploration signal.

``single_pass`` (default): all future RGB and depth positions masked, one forward over the suffix per
candidate, entropy of each position's code distribution, plain mean over the 2M positions (nats, in
``[0, log K]``). The scene's prefix (text, ego, frames) is computed once and shared by its G candidates.
``iterative``: MaskGIT-style decoding (confidence-ordered, greedy, cosine schedule); the entropy of each
position is taken at the step it is committed, then averaged; deterministic.

Example:
    >>> import torch
    >>> from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
    >>> from explorevla_rl.world_model.model import UnifiedModel
    >>> from explorevla_rl.world_model.entropy import token_entropy
    >>> tiny = TokenizerConfig(image_hw=(16, 16), downsample=8, codebook_size=16)
    >>> cfg = ModelConfig(tokenizer=tiny, dim=16,
    ...                   num_layers=1, num_heads=2)
    >>> model = UnifiedModel(cfg)
    >>> h = token_entropy(model, torch.zeros(2, 2, 3, 16, 16, dtype=torch.uint8), torch.zeros(2, 8),
    ...                   torch.tensor([1, 1]), torch.zeros(2, 4, 8, 3))
    >>> h.shape, bool((h > 0).all()), bool((h <= torch.log(torch.tensor(16.0))).all())
    (torch.Size([2, 4]), True, True)
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import torch

from explorevla_rl.world_model import functional as WF
from explorevla_rl.world_model.config import ALLOCATION_CHUNK_BYTES
from explorevla_rl.world_model.model import Prefix, UnifiedModel

__all__ = ["decode_future", "entropy_gain", "prefix_entropy", "token_entropy"]


@contextlib.contextmanager
def _eval_mode(model: torch.nn.Module) -> Iterator[None]:
    """Run the block with ``model`` in eval mode (no dropout), then give it back its own mode."""
    was_training = model.training
    model.eval()
    try:
        yield
    finally:
        model.train(was_training)


def _chunks(total: int, size: int) -> list[slice]:
    return [slice(i, min(i + size, total)) for i in range(0, total, size)]


def _candidate_chunk(model: UnifiedModel, scenes: int, chunk: int | None) -> int:
    """``chunk`` candidates a suffix batch, or (None) as many as keep ``scenes`` x chunk rows of one
    modality's float32 logits ``[rows, M, K]`` within `ALLOCATION_CHUNK_BYTES` (at least one)."""
    if chunk is not None:
        if chunk < 1:
            raise ValueError(f"candidate_chunk={chunk} must be >= 1 (or None: sized by "
                             "world_model.config.ALLOCATION_CHUNK_BYTES)")
        return chunk
    row_bytes = model.tokens_per_frame * model.tokenizer.config.codebook_size * 4  # float32 [M, K]
    return max(1, ALLOCATION_CHUNK_BYTES // (max(1, scenes) * row_bytes))


@torch.no_grad()
def token_entropy(
    model: UnifiedModel,
    image: torch.Tensor,
    state: torch.Tensor,
    command: torch.Tensor,
    trajectories: torch.Tensor,
    *,
    mode: str = "single_pass",
    candidate_chunk: int | None = None,
    steps: int = 8,
) -> torch.Tensor:
    """Mean entropy (nats) of the future RGB and depth token distributions for each candidate.

    Runs in eval mode and restores the model's mode. ``candidate_chunk`` bounds memory: at most that
    many candidates of a scene run in one suffix batch (the prefix is still computed once); the logits
    of one chunk are ``B x chunk x 2M x K`` floats (8 x 16 x 896 x 8192 x 4 B = 3.8 GB at the paper's
    scale). ``None`` (the default) sizes it so that one modality's logits of a chunk stay within
    `ALLOCATION_CHUNK_BYTES`; the entropies do not depend on it.

    Shapes:
        image uint8 [B, T+1, 3, H, W], state [B, S], command int64 [B], trajectories [B, G, P, 3] -> [B, G]
    """
    if mode not in ("single_pass", "iterative"):
        raise ValueError(f"token_entropy mode must be 'single_pass' or 'iterative', got {mode!r}")
    with _eval_mode(model):
        prefix = model.scene_prefix(image, state, command)
        return prefix_entropy(
            model, prefix, trajectories, mode=mode, candidate_chunk=candidate_chunk, steps=steps
        )


@torch.no_grad()
def entropy_gain(
    model: UnifiedModel,
    image: torch.Tensor,
    state: torch.Tensor,
    command: torch.Tensor,
    trajectories: torch.Tensor,
    *,
    candidate_chunk: int | None = None,
) -> torch.Tensor:
    """Token entropy of each candidate minus that of the model's own plan (its Gaussian mean) for the scene.

    Same signature as `token_entropy`. Subtracting the scene's reference removes what differs from scene
    to scene (how predictable the scene is at all) and keeps what the candidate adds: about 0 for a
    candidate the model finds as predictable as its own plan, positive for one that leads to views it
    cannot predict. The plan is one more suffix over the same shared prefix (plus the P plan queries).

    Shapes:
        image [B, T+1, 3, H, W], state [B, S], command [B], trajectories [B, G, P, 3] -> [B, G]
    """
    with _eval_mode(model):
        prefix = model.scene_prefix(image, state, command)
        plan, _ = model.plan_from_prefix(prefix)  # [B, P, 3]
        candidates = torch.cat(
            [plan[:, None].to(trajectories.dtype), trajectories], dim=1
        )  # [B, 1 + G, P, 3]
        h = prefix_entropy(model, prefix, candidates, candidate_chunk=candidate_chunk)  # [B, 1 + G]
        return h[:, 1:] - h[:, :1]


@torch.no_grad()
def prefix_entropy(
    model: UnifiedModel,
    prefix: Prefix,
    trajectories: torch.Tensor,
    *,
    mode: str = "single_pass",
    candidate_chunk: int | None = None,
    steps: int = 8,
) -> torch.Tensor:
    """`token_entropy` on an already computed scene prefix (``model.prefix``). Shapes: -> [B, G]."""
    B, G = trajectories.shape[:2]
    out = []
    for part in _chunks(G, _candidate_chunk(model, B, candidate_chunk)):
        traj = trajectories[:, part]
        if mode == "single_pass":
            rgb, depth = model.future_logits_from_prefix(prefix, traj)
            h = torch.cat([WF.categorical_entropy(rgb), WF.categorical_entropy(depth)], dim=-1)  # [B, g, 2M]
            out.append(h.mean(-1))
        else:
            out.append(_iterative_entropy(model, prefix, traj, steps=steps)[2])
    return torch.cat(out, dim=1)


def _iterative_entropy(
    model: UnifiedModel, prefix: Prefix, trajectories: torch.Tensor, *, steps: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Greedy MaskGIT decoding of both future frames; returns codes [B,G,M] x 2 and mean entropy [B,G]."""
    B, G = trajectories.shape[:2]
    M, mask_id = model.tokens_per_frame, model.mask_id
    codes = torch.full((B, G, 2 * M), mask_id, dtype=torch.long, device=trajectories.device)
    entropy = torch.zeros(B, G, 2 * M, device=trajectories.device)
    for step in range(steps):
        rgb, depth = model.future_logits_from_prefix(prefix, trajectories, codes[..., :M], codes[..., M:])
        logits = torch.cat([rgb, depth], dim=2).float()  # [B, G, 2M, K]
        unknown = codes == mask_id
        h = WF.categorical_entropy(logits)
        log_p = torch.log_softmax(logits, dim=-1)
        conf, best = log_p.max(dim=-1)  # [B, G, 2M]
        ratio = (step + 1) / steps
        still_masked = math.floor(2 * M * float(WF.cosine_mask_ratio(torch.tensor(ratio))))
        conf = torch.where(unknown, conf, torch.full_like(conf, math.inf))
        order = conf.argsort(dim=-1, descending=True)  # known first, then most confident
        rank = order.argsort(dim=-1)
        commit = unknown & (rank < 2 * M - still_masked)
        codes = torch.where(commit, best, codes)
        entropy = torch.where(commit, h, entropy)
    return codes[..., :M], codes[..., M:], entropy.mean(-1)


@torch.no_grad()
def decode_future(
    model: UnifiedModel,
    image: torch.Tensor,
    state: torch.Tensor,
    command: torch.Tensor,
    trajectories: torch.Tensor,
    *,
    steps: int = 8,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Imagine the future frames for each trajectory (greedy MaskGIT decoding, then the tokenizer's decoder).

    Shapes:
        image [B, T+1, 3, H, W], ..., trajectories [B, G, P, 3] ->
        rgb float [B, G, 3, H, W] in [0, 1], depth_m [B, G, H, W]
    """
    with _eval_mode(model):
        prefix = model.scene_prefix(image, state, command)
        rgb_codes, depth_codes, _ = _iterative_entropy(model, prefix, trajectories, steps=steps)
        B, G, M = rgb_codes.shape
        rgb = model.tokenizer.decode_rgb(rgb_codes.reshape(B * G, M))
        depth = model.tokenizer.decode_depth(depth_codes.reshape(B * G, M))
        return rgb.view(B, G, *rgb.shape[1:]), depth.view(B, G, *depth.shape[1:])

"""Which proposals cannot be scored, and why: `InvalidReason` codes and the error of ``strict=True``.

Example:
    >>> import torch
    >>> from explorevla_rl.scoring.validity import InvalidReason, proposal_reasons
    >>> reason = proposal_reasons(torch.tensor([[[[0.0, 0.0, 0.0]], [[float("inf"), 0.0, 0.0]]]]))
    >>> [InvalidReason(int(r)).name for r in reason[0]]
    ['OK', 'NON_FINITE']
"""

from __future__ import annotations

from enum import IntEnum

import torch

__all__ = [
    "InvalidReason",
    "check_prev_proposals",
    "check_proposals",
    "prev_reasons",
    "proposal_reasons",
    "raise_invalid",
]

#: invalid rows named in the error of ``strict=True`` (the rest are counted)
SHOWN_ROWS = 10


class InvalidReason(IntEnum):
    """Why a proposal was not scored (its score is 0).

    Example:
        >>> InvalidReason(1).name, int(InvalidReason.SIMULATION_FAILED)
        ('NON_FINITE', 3)
    """

    OK = 0
    NON_FINITE = 1  # NaN or inf in the poses
    WRONG_SHAPE = 2  # poses not [P >= 1, 3]
    SIMULATION_FAILED = 3  # the tracker produced non-finite states
    PREV_NON_FINITE = 4  # NaN or inf in the previous frame's proposal (v2: EC cannot be computed)


def proposal_reasons(proposals: torch.Tensor) -> torch.Tensor:
    """The `InvalidReason` of every proposal before simulation.

    Shapes:
        proposals [B, G, P, C] -> int64 [B, G] (WRONG_SHAPE for all unless C = 3 and P >= 1)
    """
    B, G = proposals.shape[:2]
    reason = torch.zeros(B, G, dtype=torch.int64, device=proposals.device)
    if proposals.shape[-1] != 3 or proposals.shape[-2] < 1:
        return reason.fill_(int(InvalidReason.WRONG_SHAPE))
    finite = torch.isfinite(proposals).flatten(2).all(-1)
    return torch.where(finite, reason, torch.full_like(reason, int(InvalidReason.NON_FINITE)))


def check_proposals(proposals: object) -> None:
    """Refuse what is not a ``[B, G, P, C]`` floating-point tensor of poses (a bool or complex tensor would
    be scored as numbers), naming what was given."""
    if not isinstance(proposals, torch.Tensor) or proposals.ndim != 4:
        shape = tuple(proposals.shape) if isinstance(proposals, torch.Tensor) else type(proposals).__name__
        raise ValueError(f"proposals must be a tensor [B, G, P, 3] (rear-axle frame), got {shape}")
    if not proposals.is_floating_point():
        raise ValueError(
            f"proposals must be a floating-point tensor of poses (x_m, y_m, heading_rad), got dtype "
            f"{proposals.dtype}; convert them with .double()"
        )


def check_prev_proposals(prev: object, B: int, G: int) -> None:
    """Refuse previous-frame proposals that are not a floating-point ``[B, G, P' >= 1, 3]`` tensor."""
    if prev is None:
        return
    want = f"prev_proposals must be a floating-point tensor [B={B}, G={G}, P' >= 1, 3] (the previous frame's"
    if not isinstance(prev, torch.Tensor):
        raise ValueError(f"{want} poses), got {type(prev).__name__}")
    shape_ok = prev.ndim == 4 and tuple(prev.shape[:2]) == (B, G) and prev.shape[2] >= 1
    shape_ok = shape_ok and prev.shape[3] == 3
    if not shape_ok or not prev.is_floating_point():
        raise ValueError(f"{want} poses), got {prev.dtype} {tuple(prev.shape)}")


def prev_reasons(prev: torch.Tensor, reason: torch.Tensor) -> torch.Tensor:
    """``reason [B, G]``, PREV_NON_FINITE where a still valid row's ``prev [B, G, P', 3]`` is not finite."""
    finite = torch.isfinite(prev).flatten(2).all(-1)
    flag = (reason == InvalidReason.OK) & ~finite
    return torch.where(flag, torch.full_like(reason, int(InvalidReason.PREV_NON_FINITE)), reason)


def raise_invalid(reason: torch.Tensor) -> None:
    """Raise the ``ValueError`` of ``strict=True``, naming the invalid rows of ``reason [B, G]``."""
    bad = (reason != InvalidReason.OK).nonzero().tolist()
    shown = ", ".join(
        f"(scene {b}, proposal {g}): {InvalidReason(int(reason[b, g])).name}" for b, g in bad[:SHOWN_ROWS]
    )
    more = f" and {len(bad) - SHOWN_ROWS} more" if len(bad) > SHOWN_ROWS else ""
    raise ValueError(
        f"{len(bad)} invalid proposal(s): {shown}{more}. Proposals (and v2's previous-frame proposals) must "
        "be finite [B, G, P, 3] poses (x, y, heading) in the rear-axle frame; use strict=False to score "
        "them 0"
    )

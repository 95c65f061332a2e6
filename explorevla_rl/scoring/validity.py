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

__all__ = ["InvalidReason", "proposal_reasons", "raise_invalid"]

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


def raise_invalid(reason: torch.Tensor) -> None:
    """Raise the ``ValueError`` of ``strict=True``, naming the invalid rows of ``reason [B, G]``."""
    bad = (reason != InvalidReason.OK).nonzero().tolist()
    shown = ", ".join(
        f"(scene {b}, proposal {g}): {InvalidReason(int(reason[b, g])).name}" for b, g in bad[:SHOWN_ROWS]
    )
    more = f" and {len(bad) - SHOWN_ROWS} more" if len(bad) > SHOWN_ROWS else ""
    raise ValueError(
        f"{len(bad)} invalid proposal(s): {shown}{more}. Proposals must be finite [B, G, P, 3] "
        "poses (x, y, heading) in the rear-axle frame; use strict=False to score them 0"
    )

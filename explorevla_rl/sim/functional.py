"""Pure maths of the closed-loop world (torch, batched, any device): paths, IDM, leads, episode scores.

Nothing here keeps state; `sim.agents` and `sim.world` compose these functions.

Example:
    >>> import torch
    >>> from explorevla_rl.sim import functional as F
    >>> F.idm_acceleration(torch.tensor([10.0]), torch.tensor([10.0]), gap_m=torch.tensor([1e9]),
    ...                    closing_mps=torch.tensor([0.0])).tolist()  # free road at the desired speed
    [0.0]
    >>> one = torch.tensor([1.0])
    >>> F.closed_loop_score({"nc": one, "dac": one, "ddc": torch.tensor([1.0]),
    ...                      "making_progress": torch.tensor([1.0]), "ep": torch.tensor([1.0]),
    ...                      "ttc": torch.tensor([1.0]), "speed_limit": torch.tensor([0.5]),
    ...                      "comfort": torch.tensor([1.0])}).tolist()  # (5 + 5 + 4 * 0.5 + 2) / 16
    [0.875]
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "CLS_WEIGHTS",
    "HD_WEIGHTS",
    "MAKING_PROGRESS_RATIO",
    "MAX_OVERSPEED_MPS",
    "MIN_EXPERT_PROGRESS_M",
    "closed_loop_score",
    "corridor_gaps",
    "desired_gap",
    "hd_score",
    "idm_acceleration",
    "nearest_lead",
    "path_interp",
    "progress_ratio",
    "speed_limit_compliance",
]

#: nuPlan CLS weights of the averaged metrics: ego progress, TTC, speed limit, comfort
CLS_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "speed_limit": 4.0, "comfort": 2.0}
#: the multiplied metrics of CLS
CLS_MULTIPLIERS = ("nc", "dac", "ddc", "making_progress")
#: HUGSIM HD-Score weights of the per-step averaged metrics
HD_WEIGHTS = {"ttc": 5.0, "comfort": 2.0}
MAKING_PROGRESS_RATIO = 0.2  # nuPlan ego_is_making_progress: at least 20 % of the expert's progress
MIN_EXPERT_PROGRESS_M = 5.0  # below this the expert did not move: progress counts as complete
MAX_OVERSPEED_MPS = 2.23  # nuPlan speed_limit_compliance: mean overspeed that scores 0


def path_interp(
    key: Tensor,
    xy: Tensor,
    heading: Tensor,
    first: Tensor,
    last: Tensor,
    offset: Tensor,
    length: Tensor,
    s: Tensor,
) -> tuple[Tensor, Tensor]:
    """Points and headings of polylines at arc lengths ``s``, beyond the ends straight on (as
    `scenes.synthetic.geometry.Path.interp`).

    The polylines are stored flat, one after the other: ``key`` is each vertex's arc length plus its
    polyline's ``offset`` (strictly increasing over all of them), so that one ``searchsorted`` finds every
    query's segment; ``first`` / ``last`` are each queried polyline's first and last vertex and ``length``
    its arc length.

    Shapes:
        key [N], xy [N, 2], heading [N]; first, last int64 / offset, length [...] (the queried polyline of
        each row); s [..., Q] -> xy [..., Q, 2], heading [..., Q]
    """
    sq = torch.minimum(s.clamp(min=0.0), length[..., None])
    flat_key = (sq + offset[..., None]).reshape(-1).contiguous()
    idx = torch.searchsorted(key, flat_key, right=True).reshape(sq.shape) - 1
    idx = torch.minimum(torch.maximum(idx, first[..., None]), (last - 1).clamp(min=0)[..., None])
    flat = idx.reshape(-1)
    k0, k1 = key[flat].reshape(idx.shape), key[flat + 1].reshape(idx.shape)
    u = ((sq + offset[..., None] - k0) / (k1 - k0).clamp(min=1e-12)).clamp(0.0, 1.0)
    xy0, xy1 = xy[flat].reshape(*idx.shape, 2), xy[flat + 1].reshape(*idx.shape, 2)
    h0, h1 = heading[flat].reshape(idx.shape), heading[flat + 1].reshape(idx.shape)
    h = h0 + u * (h1 - h0)
    out = xy0 + u[..., None] * (xy1 - xy0)
    over = (s - sq)[..., None]
    return out + over * torch.stack([torch.cos(h), torch.sin(h)], -1), h


def idm_acceleration(
    v_mps: Tensor,
    v_desired_mps: Tensor,
    *,
    gap_m: Tensor,
    closing_mps: Tensor,
    a_max_mps2: float = 1.5,
    b_comf_mps2: float = 2.0,
    headway_s: float = 1.5,
    min_gap_m: float = 2.5,
    exponent: float = 4.0,
) -> Tensor:
    """The intelligent driver model's acceleration behind a lead ``gap_m`` ahead closing at ``closing_mps``.

    ``a = a_max (1 - (v / v0)^d - (s* / s)^2)``, ``s* = s0 + max(0, v T + v dv / (2 sqrt(a_max b)))``
    (the constants of `scenes.synthetic.planner.IDMParams`). An infinite gap is the free road.

    Shapes:
        all [...] -> [...] m/s^2
    """
    free = 1.0 - (v_mps / v_desired_mps.clamp(min=0.5)) ** exponent
    s_star = min_gap_m + (
        v_mps * headway_s + v_mps * closing_mps / (2.0 * math.sqrt(a_max_mps2 * b_comf_mps2))
    ).clamp(min=0.0)
    interaction = (s_star / gap_m.clamp(min=0.1)) ** 2
    return a_max_mps2 * (free - interaction)


def desired_gap(
    v_mps: Tensor,
    closing_mps: Tensor,
    *,
    a_max_mps2: float = 1.5,
    b_comf_mps2: float = 2.0,
    headway_s: float = 1.5,
    min_gap_m: float = 2.5,
) -> Tensor:
    """IDM's desired gap ``s*`` (m). Shapes: [...] -> [...]."""
    return min_gap_m + (
        v_mps * headway_s + v_mps * closing_mps / (2.0 * math.sqrt(a_max_mps2 * b_comf_mps2))
    ).clamp(min=0.0)


def corridor_gaps(
    sample_xy: Tensor,
    sample_heading: Tensor,
    sample_along_m: Tensor,
    half_width_m: Tensor,
    box_center: Tensor,
    box_heading: Tensor,
    box_half_length: Tensor,
    box_half_width: Tensor,
    box_speed_mps: Tensor,
    box_valid: Tensor,
    *,
    margin_m: float = 0.3,
    behind_m: float = 60.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """Which boxes are in each path's corridor, and how far ahead.

    Each path is sampled ahead of its agent (``sample_along_m`` from the agent's front bumper); a box is in
    the corridor (``in_lane``) when its extent across the path at the nearest sample overlaps the agent's
    half width plus ``margin_m``, from ``behind_m`` behind the bumper to the last sample. A box in the
    corridor ahead is a lead: its gap runs from the front bumper to the box's near face (``inf`` for the
    others), and its speed is measured along the path.

    Shapes:
        sample_xy [B, M, S, 2], sample_heading / sample_along_m [B, M, S] (along increasing), half_width_m
        [B, M]; box_center [B, C, 2], box_heading / box_half_length / box_half_width / box_speed_mps [B, C],
        box_valid bool [B, M, C] -> gap_m [B, M, C], speed_along_mps [B, M, C], in_lane bool [B, M, C]
    """
    rel = box_center[:, None, :, None, :] - sample_xy[:, :, None, :, :]  # [B, M, C, S, 2]
    dist2 = (rel * rel).sum(-1)
    pick = dist2.argmin(-1)[..., None]  # [B, M, C, 1]: the nearest sample
    r = torch.gather(rel, 3, pick[..., None].expand(*pick.shape, 2))[..., 0, :]  # [B, M, C, 2]
    h = torch.gather(sample_heading[:, :, None, :].expand(*rel.shape[:-1]), 3, pick)[..., 0]  # [B, M, C]
    base = torch.gather(sample_along_m[:, :, None, :].expand(*rel.shape[:-1]), 3, pick)[..., 0]
    c, s = torch.cos(h), torch.sin(h)
    along = base + c * r[..., 0] + s * r[..., 1]
    lateral = -s * r[..., 0] + c * r[..., 1]
    dh = box_heading[:, None, :] - h  # [B, M, C]
    cd, sd = torch.cos(dh).abs(), torch.sin(dh).abs()
    hl, hw = box_half_length[:, None, :], box_half_width[:, None, :]
    extent_across = cd * hw + sd * hl
    extent_along = cd * hl + sd * hw
    beside = lateral.abs() - extent_across < half_width_m[..., None] + margin_m
    last = sample_along_m[..., -1:]  # [B, M, 1]
    in_lane = box_valid & beside & (along + extent_along > -behind_m) & (along - extent_along < last)
    gap = along - extent_along
    lead = in_lane & (gap > -1.0) & (along + extent_along > 0.0)
    gap = torch.where(lead, gap, torch.full_like(gap, math.inf))
    return gap, box_speed_mps[:, None, :].expand_as(gap) * torch.cos(dh), in_lane


def nearest_lead(gap_m: Tensor, speed_mps: Tensor) -> tuple[Tensor, Tensor]:
    """The nearest lead's gap and speed. Shapes: gap_m, speed_mps [B, M, C] -> [B, M], [B, M]."""
    best = gap_m.argmin(-1, keepdim=True)
    return torch.gather(gap_m, -1, best)[..., 0], torch.gather(speed_mps, -1, best)[..., 0]


def progress_ratio(progress_m: Tensor, expert_progress_m: Tensor) -> Tensor:
    """Ego progress along the route relative to the expert's, clipped to [0, 1]; 1 when the expert moved
    less than `MIN_EXPERT_PROGRESS_M` (nuPlan ego_progress_along_expert_route). Shapes: [...] -> [...]."""
    ratio = (progress_m / expert_progress_m.clamp(min=1e-9)).clamp(0.0, 1.0)
    return torch.where(expert_progress_m < MIN_EXPERT_PROGRESS_M, torch.ones_like(ratio), ratio)


def speed_limit_compliance(overspeed_sum_mps: Tensor, num_frames: Tensor) -> Tensor:
    """``max(0, 1 - mean overspeed / 2.23 m/s)`` over the executed frames. Shapes: [...] -> [...]."""
    mean = overspeed_sum_mps / num_frames.clamp(min=1).to(overspeed_sum_mps.dtype)
    return (1.0 - mean / MAX_OVERSPEED_MPS).clamp(min=0.0)


def closed_loop_score(metrics: dict[str, Tensor]) -> Tensor:
    """nuPlan's CLS: the product of NC, DAC, DDC and making-progress times the weighted mean of EP, TTC,
    speed-limit compliance and comfort (weights 5, 5, 4, 2). Shapes: each [...] -> [...]."""
    product = torch.ones_like(metrics["nc"])
    for name in CLS_MULTIPLIERS:
        product = product * metrics[name]
    weighted = sum(w * metrics[name] for name, w in CLS_WEIGHTS.items()) / sum(CLS_WEIGHTS.values())
    return product * weighted


def hd_score(
    step_nc: Tensor,
    step_dac: Tensor,
    step_ttc: Tensor,
    step_comfort: Tensor,
    steps_done: Tensor,
    route_completion: Tensor,
) -> Tensor:
    """HUGSIM-style HD-Score: route completion times the mean over the executed steps of
    ``NC x DAC x (5 TTC + 2 comfort) / 7``.

    Shapes:
        step_* [B, K] (entries past ``steps_done`` are ignored), steps_done int [B], route_completion [B]
        -> [B]
    """
    K = step_nc.shape[-1]
    valid = torch.arange(K, device=step_nc.device) < steps_done[:, None]
    weighted = (HD_WEIGHTS["ttc"] * step_ttc + HD_WEIGHTS["comfort"] * step_comfort) / sum(
        HD_WEIGHTS.values()
    )
    per_step = torch.where(valid, step_nc * step_dac * weighted, torch.zeros_like(weighted))
    mean = per_step.sum(-1) / steps_done.clamp(min=1).to(per_step.dtype)
    return route_completion * mean

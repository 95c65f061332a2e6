"""The PDM sub-metrics as pure functions over batched tensors (NAVSIM v1.1 PDMS and v2.2 EPDMS).

Every function works on ``n`` rows (proposals) with their simulated states ``[n, 41, 11]`` (in a local
frame: global minus the scene origin, float64) and a per-row ``scene_index`` into a `MetricContext`, the
per-scene data prepared once by `build_context` (both in `context.py`). Nothing loops over proposals or
agents. The collision metrics (NC, TTC) live in `collisions.py`, the map-area flags in `area_flags.py`; these
and the context are re-exported here.

Example:
    >>> import torch
    >>> from explorevla_rl.scoring import metrics
    >>> metrics.driving_direction(torch.zeros(2, 41), torch.ones(2, 41, dtype=torch.bool)).tolist()
    [1.0, 1.0]
    >>> far = torch.ones(1, 41, dtype=torch.bool)
    >>> metrics.lane_keeping(far, torch.zeros(1, 41, dtype=torch.bool)).tolist()
    [0.0]
"""

from __future__ import annotations

import math

import torch

from explorevla_rl.scoring import geometry
from explorevla_rl.scoring.area_flags import EgoAreaIndex, ego_areas
from explorevla_rl.scoring.collisions import ego_contacts, no_at_fault_collision, time_to_collision
from explorevla_rl.scoring.context import (
    NUM_STATES,
    PROJECT_GROUP,
    WITHIN_GROUP,
    MetricContext,
    build_context,
)
from explorevla_rl.scoring.geometry import OBB
from explorevla_rl.scoring.simulation import DT_S

__all__ = [
    "NUM_STATES",
    "EgoAreaIndex",
    "MetricContext",
    "build_context",
    "driving_direction",
    "ego_areas",
    "ego_contacts",
    "ego_progress",
    "human_filter",
    "lane_keeping",
    "lane_keeping_far",
    "no_at_fault_collision",
    "progress_raw",
    "progress_start",
    "time_to_collision",
    "traffic_light_compliance",
]

DDC_HORIZON = 10  # window of 11 samples
DDC_COMPLY_M, DDC_VIOLATE_M = 2.0, 6.0
PROGRESS_MIN_M = 5.0
LK_DEVIATION_M = 0.5
LK_STEPS = math.ceil(2.0 / DT_S - 1e-9)  # 20 consecutive steps


# --------------------------------------------------------------------------------------------------
# map-based metrics
def drivable_area(areas: torch.Tensor) -> torch.Tensor:
    """DAC in {0, 1}: 0 when any corner leaves the drivable area at any step. areas [n, 41, 3] -> [n]."""
    return torch.where(areas[..., EgoAreaIndex.NON_DRIVABLE_AREA].any(-1), 0.0, 1.0).to(torch.float64)


def center_steps(states: torch.Tensor, *, ego: OBB | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Box centres ``[n, 41, 2]`` and per-step centre displacement ``[n, 41]`` (0 at step 0).

    ``ego`` (`geometry.ego_obb` of the states, fields ``[n, 41]``) saves recomputing the centres.
    """
    ego = geometry.ego_obb(states[..., :3]) if ego is None else ego
    center = torch.stack([ego.cx, ego.cy], -1)
    step = torch.linalg.vector_norm(center[:, 1:] - center[:, :-1], dim=-1)
    return center, torch.cat([step.new_zeros(step.shape[0], 1), step], 1)


def driving_direction(step_m: torch.Tensor, counted: torch.Tensor) -> torch.Tensor:
    """DDC in {0, 0.5, 1} from the centre displacement of counted (oncoming) steps over 11-sample windows.

    ``counted`` is the oncoming flag (v1) or oncoming and not in an intersection (v2.1+).

    Shapes:
        step_m [n, 41], counted bool [n, 41] -> [n]
    """
    step = torch.where(counted, step_m, torch.zeros_like(step_m))
    padded = torch.cat([step.new_zeros(step.shape[0], DDC_HORIZON), step], 1)
    window = padded.unfold(1, DDC_HORIZON + 1, 1).sum(-1)  # [n, 41]
    worst = window.amax(-1)
    return torch.where(worst < DDC_COMPLY_M, 1.0, torch.where(worst < DDC_VIOLATE_M, 0.5, 0.0)).to(
        step_m.dtype
    )


def traffic_light_compliance(
    states: torch.Tensor, scene_index: torch.Tensor, ctx: MetricContext, *, ego: OBB | None = None
) -> torch.Tensor:
    """TLC in {0, 1}: 0 when the ego box touches an on-route red lane connector at any step.

    Shapes:
        states [n, 41, 11] -> [n]
    """
    n = states.shape[0]
    out = states.new_ones(n)
    L = ctx.light_active.shape[1]
    if L == 0 or n == 0:
        return out
    # the ego box's bounding box from its half extents, widened far above the corners' rounding error
    ego = geometry.ego_obb(states[..., :3]) if ego is None else ego  # fields [n, 41]
    hl, hw = geometry.EGO_HALF_LENGTH_M, geometry.EGO_HALF_WIDTH_M
    ca, sa = ego.cos.abs(), ego.sin.abs()
    slack = 1e-9 * (1.0 + ego.cx.abs() + ego.cy.abs())
    ext_x, ext_y = hl * ca + hw * sa + slack, hl * sa + hw * ca + slack  # [n, 41]
    box = ctx.light_box[scene_index]  # [n, L, 4]
    active = ctx.light_active[scene_index].transpose(1, 2)  # [n, 41, L]
    cand = (
        active
        & ((ego.cx - ext_x)[..., None] <= box[:, None, :, 2])
        & ((ego.cx + ext_x)[..., None] >= box[:, None, :, 0])
        & ((ego.cy - ext_y)[..., None] <= box[:, None, :, 3])
        & ((ego.cy + ext_y)[..., None] >= box[:, None, :, 1])
    )
    r, t, li = cand.nonzero(as_tuple=True)
    if r.numel() == 0:
        return out
    sc = scene_index[r]
    corners, _ = geometry.ego_footprint(states[r, t, :3])  # [K, 4, 2] of the candidates only
    hit = geometry.box_intersects_polygon(
        corners, ctx.light_start[sc, li], ctx.light_end[sc, li], ctx.light_edge_valid[sc, li]
    )
    bad = torch.zeros(n, dtype=torch.int32, device=states.device).index_add_(0, r, hit.to(torch.int32)) > 0
    return torch.where(bad, torch.zeros_like(out), out)


def lane_keeping_far(center: torch.Tensor, scene_index: torch.Tensor, ctx: MetricContext) -> torch.Tensor:
    """Whether the box centre is more than 0.5 m from the centerline. center [n, 41, 2] -> bool [n, 41]."""
    near = geometry.polyline_distance_within(
        center,
        scene_index,
        ctx.centerline,
        ctx.centerline_valid,
        LK_DEVIATION_M,
        segments_per_group=WITHIN_GROUP,
        index=ctx.centerline_within,
    )
    return ~near


def lane_keeping(far: torch.Tensor, in_intersection: torch.Tensor) -> torch.Tensor:
    """LK in {0, 1}: 0 after 20 consecutive far steps; intersection steps are skipped (no reset).

    Shapes:
        far, in_intersection bool [n, 41] -> [n]
    """
    counted_far = far & ~in_intersection
    reset = ~far & ~in_intersection
    total = torch.cumsum(counted_far.to(torch.int64), 1)  # far steps so far
    base = torch.cummax(torch.where(reset, total, torch.zeros_like(total)), 1).values
    run = total - base
    return torch.where((run >= LK_STEPS).any(-1), 0.0, 1.0).to(torch.float64)


def progress_raw(center: torch.Tensor, scene_index: torch.Tensor, ctx: MetricContext) -> torch.Tensor:
    """Progress along the centerline from the first to the last box centre, clipped at 0.

    With ``ctx.start_progress_m`` (every row starts from its scene's initial state) only the last centre
    is projected.

    Shapes:
        center [n, 41, 2] -> [n] metres
    """
    kw = {"segments_per_group": PROJECT_GROUP, "index": ctx.centerline_project}
    if ctx.start_progress_m is not None:
        end = geometry.polyline_project(
            center[:, -1:], scene_index, ctx.centerline, ctx.centerline_valid, **kw
        )
        return (end[:, 0] - torch.index_select(ctx.start_progress_m, 0, scene_index)).clamp(min=0.0)
    ends = torch.stack([center[:, 0], center[:, -1]], 1)  # [n, 2, 2]
    s = geometry.polyline_project(ends, scene_index, ctx.centerline, ctx.centerline_valid, **kw)
    return (s[:, 1] - s[:, 0]).clamp(min=0.0)


def progress_start(center0: torch.Tensor, ctx: MetricContext) -> torch.Tensor:
    """Arc length of each scene's step-0 box centre (`MetricContext.start_progress_m`).

    Shapes:
        center0 [B, 1, 2] -> [B] metres
    """
    B = center0.shape[0]
    scene = torch.arange(B, device=center0.device)
    kw = {"segments_per_group": PROJECT_GROUP, "index": ctx.centerline_project}
    return geometry.polyline_project(center0, scene, ctx.centerline, ctx.centerline_valid, **kw)[:, 0]


def ego_progress(
    raw_m: torch.Tensor, multiplier: torch.Tensor, ref_masked_m: torch.Tensor, *, version: str
) -> torch.Tensor:
    """EP normalised per candidate against the reference's masked progress (pairwise, as the benchmark).

    v1: ``masked / max(ref, masked)`` if that max > 5 m else 1 (0 where the multiplier is 0);
    v2: ``clip(raw / max(ref, masked), 0, 1)`` if max > 5 m else 1.

    Shapes:
        raw_m, multiplier, ref_masked_m [...] -> [...]
    """
    masked = raw_m * multiplier
    m = torch.maximum(ref_masked_m, masked)
    safe = torch.where(m > PROGRESS_MIN_M, m, torch.ones_like(m))
    if version == "v1":
        below = torch.where(multiplier == 0.0, 0.0, 1.0).to(raw_m.dtype)
        return torch.where(m > PROGRESS_MIN_M, masked / safe, below)
    return torch.where(m > PROGRESS_MIN_M, (raw_m / safe).clamp(0.0, 1.0), torch.ones_like(m))


def human_filter(agent: torch.Tensor, human: torch.Tensor) -> torch.Tensor:
    """v2.2 false-positive filter: a metric the human scores exactly 0 becomes 1 for the agent."""
    return torch.where(human == 0.0, torch.ones_like(agent), agent)

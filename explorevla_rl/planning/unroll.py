"""The IDM unroll of PDM-Closed's proposals (``PDMGenerator``), batched over scenes, paths and policies.

State per proposal and step: IDM progress and speed, the lead record (progress, speed, rear length) and
the pose on the path. Step 0 projects the ego rear axle onto each path; steps 1.. do lead update (odd
steps copy, even steps search the corridor), IDM update, pose update. Only the time axis is a loop.

Example:
    >>> import torch
    >>> from explorevla_rl.planning import functional as F
    >>> from explorevla_rl.planning.unroll import UnrollState, init_unroll
    >>> line = torch.stack([torch.arange(0.0, 200.0, 1.0, dtype=torch.float64),
    ...                     torch.zeros(200, dtype=torch.float64), torch.zeros(200, dtype=torch.float64)], -1)
    >>> path = F.make_path(line[None, None], torch.ones(1, 1, 200, dtype=torch.bool))  # [B=1, paths=1]
    >>> st = init_unroll(path, torch.tensor([[5.0, 0.5]], dtype=torch.float64),
    ...                  torch.tensor([3.0], dtype=torch.float64), num_policies=5, num_steps=51)
    >>> st.progress_m.shape, st.progress_m[0, 0, 0, 0].item(), st.pose[0, 0, 0, 0].tolist()
    (torch.Size([1, 1, 5, 51]), 5.0, [5.0, 0.0, 0.0])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from explorevla_rl.angles import wrap_angle
from explorevla_rl.planning import functional as F
from explorevla_rl.planning.observation import DT_S, SAMPLE_STEP, PlannerObservation
from explorevla_rl.scoring.geometry import EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M, ego_footprint

__all__ = ["Corridor", "UnrollState", "build_corridor", "init_unroll", "light_obstacles", "run_steps"]

OUTPUT_HORIZON_STEPS = 50  # the corridor length uses the output trajectory's 50 steps


@dataclass
class UnrollState:
    """Unroll buffers over all steps (filled in place).

    Shapes:
        progress_m, speed_mps [B, P, K, T]; lead [B, P, K, T, 3] (progress_m, speed_mps, rear_m);
        pose [B, P, K, T, 3] (global x, y, heading on the path) with P paths, K policies, T steps

    Example:
        >>> z, z3 = torch.zeros(1, 3, 5, 51), torch.zeros(1, 3, 5, 51, 3)
        >>> UnrollState(z, z, z3, z3).lead.shape
        torch.Size([1, 3, 5, 51, 3])
    """

    progress_m: Tensor
    speed_mps: Tensor
    lead: Tensor
    pose: Tensor


@dataclass
class Corridor:
    """Each path's driving corridor: the path ahead of the ego, buffered by half the ego width.

    Shapes:
        line [B, P, C, 2] (first ``num_points`` real, >= 2), num_points [B, P], start_cap / end_cap
        [B, P, 4, 2] (the square caps), box [B, P, 4] (x_lo, y_lo, x_hi, y_hi incl. the buffer)

    Example:
        >>> line = torch.tensor([[[[0.0, 0, 0], [50.0, 0, 0], [100.0, 0, 0]]]], dtype=torch.float64)
        >>> path = F.make_path(line, torch.ones(1, 1, 3, dtype=torch.bool))
        >>> c = build_corridor(path, torch.tensor([[10.0]], dtype=torch.float64), torch.tensor([60.0]))
        >>> c.num_points.tolist(), c.line[0, 0, :3].tolist()  # [start, the one vertex in range, end]
        ([[3]], [[10.0, 0.0], [50.0, 0.0], [70.0, 0.0]])
    """

    line: Tensor
    num_points: Tensor
    start_cap: Tensor
    end_cap: Tensor
    box: Tensor


def init_unroll(
    path: F.Path, ego_xy: Tensor, ego_vx_mps: Tensor, *, num_policies: int, num_steps: int
) -> UnrollState:
    """Step 0 of every proposal: progress = projection of the rear axle, speed = ego speed, pose on the path.

    Shapes:
        path [B, P]; ego_xy [B, 2]; ego_vx_mps [B] -> `UnrollState` with T = num_steps
    """
    B, P = path.length_m.shape
    K, T = num_policies, num_steps
    s0 = F.path_project(path, ego_xy[:, None, None, :].expand(B, P, 1, 2))  # [B, P, 1]
    pose0 = F.path_interpolate(path, s0)[:, :, 0]  # [B, P, 3]
    dtype, device = ego_xy.dtype, ego_xy.device
    progress = torch.zeros(B, P, K, T, dtype=dtype, device=device)
    speed = torch.zeros_like(progress)
    pose = torch.zeros(B, P, K, T, 3, dtype=dtype, device=device)
    progress[..., 0] = s0
    speed[..., 0] = ego_vx_mps[:, None, None].to(dtype)
    pose[..., 0, :] = pose0[:, :, None]
    return UnrollState(progress, speed, torch.zeros(B, P, K, T, 3, dtype=dtype, device=device), pose)


def _cap(end: Tensor, direction: Tensor, half_width: float) -> Tensor:
    """A square cap beyond ``end`` along unit ``direction``. [..., 2] each -> corners [..., 4, 2]."""
    normal = torch.stack([-direction[..., 1], direction[..., 0]], -1)
    far = end + half_width * direction
    return torch.stack(
        [
            end + half_width * normal,
            far + half_width * normal,
            far - half_width * normal,
            end - half_width * normal,
        ],
        -2,
    )


def _unit(v: Tensor) -> Tensor:
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return torch.where(n > 0, v / torch.where(n > 0, n, torch.ones_like(n)), torch.zeros_like(v))


def build_corridor(path: F.Path, start_m: Tensor, length_m: Tensor) -> Corridor:
    """The path's vertices with ``start <= progress <= start + length``, buffered with square caps.

    With fewer than 2 such vertices the substring also holds the interpolated ends (shapely ``substring``).

    Shapes:
        path [B, P]; start_m [B, P]; length_m [B] -> `Corridor`
    """
    end_m = start_m + length_m[:, None]
    C = path.xy.shape[-2]
    idx = torch.arange(C, device=start_m.device)
    real = idx < path.num_vertices[..., None]
    inside = (
        real & (path.progress_m >= start_m[..., None]) & (path.progress_m <= end_m[..., None])
    )  # [B, P, C]
    count = inside.sum(-1)
    # compact the selected vertices to the front (they are contiguous: progress is monotone)
    first = inside.to(torch.int64).argmax(-1)  # [B, P]
    take = (first[..., None] + idx).clamp(max=C - 1)
    line = torch.gather(path.xy, -2, take[..., None].expand(*take.shape, 2))
    ends = F.path_interpolate(path, torch.stack([start_m, torch.minimum(end_m, path.length_m)], -1))[..., :2]
    width = max(C, 3)
    if width > C:
        line = torch.cat([line, line[..., -1:, :].expand(*line.shape[:-2], width - C, 2)], -2)
    # shapely ``substring`` when fewer than 2 vertices are in range: [start, (the one vertex), end]
    e0, e1 = ends[..., :1, :], ends[..., 1:, :]
    pad = e1.expand(*e1.shape[:-2], width - 2, 2)
    none_in = torch.cat([e0, e1, pad], -2)  # [..., width, 2]
    one_in = torch.cat([e0, line[..., :1, :], e1, pad[..., 1:, :]], -2)
    line = torch.where((count == 0)[..., None, None], none_in, line)
    line = torch.where((count == 1)[..., None, None], one_in, line)
    num = torch.where(count < 2, count + 2, count)
    last = torch.gather(line, -2, (num - 1)[..., None, None].expand(*num.shape, 1, 2))[..., 0, :]
    before = torch.gather(line, -2, (num - 2)[..., None, None].expand(*num.shape, 1, 2))[..., 0, :]
    w = EGO_HALF_WIDTH_M
    start_cap = _cap(line[..., 0, :], _unit(line[..., 0, :] - line[..., 1, :]), w)
    end_cap = _cap(last, _unit(last - before), w)
    # keep only the columns some corridor uses (the corridor is much shorter than the route)
    width = max(int(num.max()), 3) if num.numel() else 3
    line = line[..., :width, :]
    valid = torch.arange(width, device=start_m.device) < num[..., None]
    inf = torch.tensor(math.inf, dtype=line.dtype, device=line.device)
    lo = torch.where(valid[..., None], line, inf).amin(-2) - 2.0 * w
    hi = torch.where(valid[..., None], line, -inf).amax(-2) + 2.0 * w
    return Corridor(line, num, start_cap, end_cap, torch.cat([lo, hi], -1))


def _in_corridor(corridor: Corridor, poly: Tensor, num_vertices: Tensor) -> Tensor:
    """Which polygons meet which path corridors.

    Shapes:
        poly [B, O, V, 2], num_vertices [B, O] -> bool [B, P, O]
    """
    B, O, V = poly.shape[:3]
    P = corridor.num_points.shape[1]
    out = torch.zeros(B, P, O, dtype=torch.bool, device=poly.device)
    if O == 0:
        return out
    vmask = torch.arange(V, device=poly.device) < num_vertices[..., None]  # [B, O, V]
    inf = torch.tensor(math.inf, dtype=poly.dtype, device=poly.device)
    plo = torch.where(vmask[..., None], poly, inf).amin(-2)  # [B, O, 2]
    phi = torch.where(vmask[..., None], poly, -inf).amax(-2)
    box = corridor.box[:, :, None]  # [B, P, 1, 4]
    near = (
        (plo[:, None, :, 0] <= box[..., 2])
        & (phi[:, None, :, 0] >= box[..., 0])
        & (plo[:, None, :, 1] <= box[..., 3])
        & (phi[:, None, :, 1] >= box[..., 1])
        & (num_vertices[:, None] >= 3)
    )
    b, p, o = near.nonzero(as_tuple=True)
    if b.numel() == 0:
        return out
    pol, nv = poly[b, o], num_vertices[b, o]
    hit = F.polyline_polygon_within(corridor.line[b, p], corridor.num_points[b, p], pol, nv, EGO_HALF_WIDTH_M)
    # the square caps, only for the rest whose bounding box meets the cap's
    for cap in (corridor.start_cap, corridor.end_cap):
        c = cap[b, p]  # [M, 4, 2]
        c_lo, c_hi = c.amin(-2), c.amax(-2)
        maybe = ~hit & (c_lo <= phi[b, o]).all(-1) & (plo[b, o] <= c_hi).all(-1)
        m = maybe.nonzero()[:, 0]
        if m.numel():
            four = torch.full_like(nv[m], 4)
            hit[m] = F.polygon_distance(c[m], four, pol[m], nv[m]) <= 0.0
    out[b, p, o] = hit
    return out


def light_obstacles(path: F.Path, corridor: Corridor, obs: PlannerObservation) -> tuple[Tensor, Tensor]:
    """Red-light obstacles meeting each corridor and their centroid's progress (static, so once).

    Shapes:
        path [B, P] -> hit bool [B, P, L], progress_m [B, P, L] (-inf where not hit)
    """
    hit = _in_corridor(corridor, obs.light_xy, obs.light_num_vertices) & obs.light_valid[:, None]
    B, P, L = hit.shape
    progress = torch.full((B, P, L), -math.inf, dtype=obs.light_xy.dtype, device=obs.light_xy.device)
    b, p, li = hit.nonzero(as_tuple=True)
    if b.numel():
        cen = F.polygon_centroid(obs.light_xy[b, li], obs.light_num_vertices[b, li])
        progress[b, p, li] = F.path_project(F.path_rows(path, b * P + p), cen[:, None])[:, 0]
    return hit, progress


def _lead_update(
    path: F.Path,
    corridor: Corridor,
    obs: PlannerObservation,
    lights_hit: Tensor,
    light_progress: Tensor,
    state: UnrollState,
    step: int,
    *,
    shared: bool,
) -> Tensor:
    """The lead record of every proposal at even ``step``, from the state at ``step - 1``.

    Shapes:
        -> [B, P, K, 3] (progress_m, speed_mps, rear_m)
    """
    B, P, K = state.progress_m.shape[:3]
    A = obs.num_boxes
    sample = step // SAMPLE_STEP
    corners = obs.box_corners(sample)  # [B, A, 4, 2]
    four = torch.full((B, A), 4, dtype=torch.int64, device=corners.device)
    box_hit = _in_corridor(corridor, corners, four) & obs.box_valid[:, None]  # [B, P, A]
    # progress of the candidates' centroids along the path (box centroid = centre)
    box_progress = torch.full((B, P, A), -math.inf, dtype=corners.dtype, device=corners.device)
    b, p, a = box_hit.nonzero(as_tuple=True)
    if b.numel():
        rows = F.path_rows(path, b * P + p)
        box_progress[b, p, a] = F.path_project(rows, obs.box_center_xy[b, a, sample][:, None])[:, 0]
    cand = torch.cat([box_hit, lights_hit], -1)  # [B, P, O]
    obj_progress = torch.cat([box_progress, light_progress], -1)
    s_prev = state.progress_m[..., step - 1]  # [B, P, K]
    pose_prev = state.pose[..., step - 1, :]  # [B, P, K, 3]
    ahead = cand[:, :, None] & (obj_progress[:, :, None] > s_prev[..., None])  # [B, P, K, O]
    dist = torch.full(ahead.shape, math.inf, dtype=corners.dtype, device=corners.device)
    ego_corners, _ = ego_footprint(pose_prev)  # [B, P, K, 4, 2]
    bb, pp, kk, oo = ahead.nonzero(as_tuple=True)
    if bb.numel():
        is_box = oo < A
        e = ego_corners[bb, pp, kk]
        four_e = torch.full_like(bb, 4)
        d = torch.empty(bb.shape[0], dtype=corners.dtype, device=corners.device)
        if bool(is_box.any()):
            sel = is_box.nonzero()[:, 0]
            d[sel] = F.polygon_distance(e[sel], four_e[sel], corners[bb[sel], oo[sel]], four_e[sel])
        if bool((~is_box).any()):
            sel = (~is_box).nonzero()[:, 0]
            li = oo[sel] - A
            d[sel] = F.polygon_distance(
                e[sel], four_e[sel], obs.light_xy[bb[sel], li], obs.light_num_vertices[bb[sel], li]
            )
        dist[bb, pp, kk, oo] = d
    if dist.shape[-1]:
        best_d, best = dist.min(-1)  # [B, P, K]; first minimum wins
    else:
        best_d = torch.full(s_prev.shape, math.inf, dtype=corners.dtype, device=corners.device)
        best = torch.zeros(s_prev.shape, dtype=torch.int64, device=corners.device)
    has = torch.isfinite(best_d)
    best_box = best.clamp(max=max(A - 1, 0))
    chosen_is_box = has & (best < A)
    if A:

        def pick(x: Tensor) -> Tensor:  # [B, A] -> [B, P, K]: the chosen box's value
            return torch.gather(x[:, None, None].expand(B, P, K, A), -1, best_box[..., None])[..., 0]

        agent, speed, heading = pick(obs.box_is_agent), pick(obs.box_speed_mps), pick(obs.box_heading_rad)
    else:
        agent = torch.zeros_like(has)
        speed = heading = torch.zeros_like(best_d)
    lead_v = torch.where(
        agent, speed * torch.cos(wrap_angle(heading - pose_prev[..., 2])), torch.zeros_like(speed)
    )
    length = path.length_m[:, :, None].expand(B, P, K)
    lead_s = torch.where(has, s_prev + torch.where(has, best_d, torch.zeros_like(best_d)), length)
    s_field = F.shared_record_fill(torch.ones_like(has), lead_s, shared=shared)
    v_field = F.shared_record_fill(chosen_is_box, lead_v, shared=shared)
    r_field = F.shared_record_fill(~has, torch.full_like(lead_s, EGO_HALF_LENGTH_M), shared=shared)
    return torch.stack([s_field, v_field, r_field], -1)


def run_steps(
    path: F.Path,
    corridor: Corridor,
    obs: PlannerObservation,
    state: UnrollState,
    targets_mps: Tensor,
    steps: range,
    *,
    lights: tuple[Tensor, Tensor],
    shared: bool = True,
) -> UnrollState:
    """Advance the unroll over ``steps`` (lead, IDM, pose per step), in place.

    ``shared`` selects NAVSIM's shared lead record across the policies of a path (the 40-step proposals)
    or one record per proposal (the 41..50 extension of the chosen proposal).

    Shapes:
        path [B, P]; targets_mps [B, K] -> the same `UnrollState`
    """
    lights_hit, light_progress = lights  # [B, P, L] each, from `light_obstacles`
    targets = targets_mps[:, None, :]  # [B, 1, K]
    for i in steps:
        if i % SAMPLE_STEP:
            state.lead[..., i, :] = state.lead[..., i - 1, :]
        else:
            state.lead[..., i, :] = _lead_update(
                path, corridor, obs, lights_hit, light_progress, state, i, shared=shared
            )
        lead = state.lead[..., i, :]
        s, v = F.idm_step(
            state.progress_m[..., i - 1],
            state.speed_mps[..., i - 1],
            lead_s_m=lead[..., 0],
            lead_v_mps=lead[..., 1],
            lead_rear_m=lead[..., 2],
            target_mps=targets,
            dt_s=DT_S,
        )
        state.progress_m[..., i] = s
        state.speed_mps[..., i] = v
        state.pose[..., i, :] = F.path_interpolate(path, s)
    return state

"""The PDM sub-metrics as pure functions over batched tensors (NAVSIM v1.1 PDMS and v2.2 EPDMS).

Every function works on ``n`` rows (proposals) with their simulated states ``[n, 41, 11]`` (in a local
frame: global minus the scene origin, float64) and a per-row ``scene_index`` into a `MetricContext`, the
per-scene data prepared once by `build_context`. Nothing loops over proposals or agents.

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
from dataclasses import dataclass

import torch

from explorevla_rl import schema
from explorevla_rl.scoring import area_polygons, geometry
from explorevla_rl.scoring.area_flags import EgoAreaIndex, ego_areas
from explorevla_rl.scoring.geometry import OBB
from explorevla_rl.scoring.polyline import PolylineIndex

__all__ = [
    "EgoAreaIndex",
    "MetricContext",
    "build_context",
    "driving_direction",
    "ego_areas",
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

NUM_STATES = 41
DT_S = 0.1
STOPPED_EGO_SPEED_MPS = 5e-2  # NC: ego (and track) stopped at <= 0.05 m/s
STOPPED_TTC_SPEED_MPS = 5e-3  # TTC: steps below 0.005 m/s are skipped
AHEAD_DEG, BEHIND_DEG = 30.0, 150.0
TTC_OFFSETS = (0, 3, 6, 9)  # projection steps (x 0.1 s)
TTC_STEPS = {"v1": 41, "v2": 32}  # v1 steps 0..40, v2 0..31 (num_poses - 9)
DDC_HORIZON = 10  # window of 11 samples
DDC_COMPLY_M, DDC_VIOLATE_M = 2.0, 6.0
PROGRESS_MIN_M = 5.0
LK_DEVIATION_M = 0.5
LK_STEPS = math.ceil(2.0 / DT_S - 1e-9)  # 20 consecutive steps
PROJECT_GROUP, WITHIN_GROUP = 8, 4  # centerline segments per group: progress projection, LK distance
CONTEXT_FRAMES = {"v1": 51, "v2": 41}  # v1 observation 0..5 s, v2 0..4 s


@dataclass
class MetricContext:
    """Per-scene data the metrics read, prepared once per batch of scenes (local frame, float64).

    Shapes:
        origin [B, 2]; agent_obb fields [B, A, F]; agent_present bool [B, A, F]; agent_radius [B, A];
        agent_is_agent, agent_stopped bool [B, A]; polygons: `area_polygons.PolygonSet`;
        polygon_layer int64 [B, Q];
        polygon_on_route bool [B, Q]; centerline [B, C, 2]; centerline_valid bool [B, C];
        centerline_project / centerline_within: `PolylineIndex` of the centerline for progress / LK
        (None without a centerline; within: v2 only); start_progress_m [B] or None: the arc length of the
        step-0 box centre, shared by every row of a scene (set by the scorer, which knows that state);
        light_start / light_end [B, L, V, 2]; light_edge_valid bool [B, L, V]; light_box [B, L, 4];
        light_active bool [B, L, 41]
    """

    version: str
    origin: torch.Tensor
    agent_obb: OBB
    agent_present: torch.Tensor
    agent_radius: torch.Tensor
    agent_is_agent: torch.Tensor
    agent_stopped: torch.Tensor
    polygons: area_polygons.PolygonSet
    polygon_layer: torch.Tensor
    polygon_on_route: torch.Tensor
    centerline: torch.Tensor
    centerline_valid: torch.Tensor
    centerline_project: PolylineIndex | None
    centerline_within: PolylineIndex | None
    light_start: torch.Tensor
    light_end: torch.Tensor
    light_edge_valid: torch.Tensor
    light_box: torch.Tensor
    light_active: torch.Tensor
    start_progress_m: torch.Tensor | None = None


def build_context(scenes, *, version: str, summarise: bool = True) -> MetricContext:
    """Prepare the per-scene tensors of a batch of scenes ``[B]`` for ``version`` ("v1" or "v2").

    ``summarise=False`` leaves the polygon strips' summaries to the queries (`area_polygons.PolygonSet`):
    cheaper for a context used by one call.

    v2 removes every track whose frame-0 box intersects the initial ego box (log-replay traffic); the
    collision classification reads each track's first appearance within the version's frames.
    """
    if version not in CONTEXT_FRAMES:
        raise ValueError(f"version must be 'v1' or 'v2', got {version!r}")
    F = CONTEXT_FRAMES[version]
    origin = scenes.ego_pose[:, -1, :2].clone()  # [B, 2]
    B = origin.shape[0]
    shift = origin[:, None, None, :]
    # agents
    pose = scenes.agent_pose[:, :, :F].clone()  # [B, A, F, 3]
    pose[..., :2] = pose[..., :2] - shift
    size = scenes.agent_size_m  # [B, A, 3]
    obb = OBB.from_pose(
        pose, size[:, :, None, 0].expand_as(pose[..., 0]), size[:, :, None, 1].expand_as(pose[..., 0])
    )
    obb = OBB(*(x.contiguous() for x in (obb.cx, obb.cy, obb.cos, obb.sin, obb.half_length, obb.half_width)))
    present = scenes.agent_present[:, :, :F] & scenes.agent_valid[:, :, None]
    if version == "v2" and present.shape[1]:
        ego0 = geometry.ego_obb(torch.cat([torch.zeros_like(origin), scenes.ego_pose[:, -1, 2:]], -1))  # [B]
        first = OBB(
            obb.cx[:, :, 0],
            obb.cy[:, :, 0],
            obb.cos[:, :, 0],
            obb.sin[:, :, 0],
            obb.half_length[:, :, 0],
            obb.half_width[:, :, 0],
        )
        ego0b = OBB(
            ego0.cx[:, None],
            ego0.cy[:, None],
            ego0.cos[:, None],
            ego0.sin[:, None],
            ego0.half_length,
            ego0.half_width,
        )
        overlap = geometry.obb_intersects(ego0b, first) & present[:, :, 0]
        present = present & ~overlap[:, :, None]
    first_idx = present.to(torch.int64).argmax(-1)  # [B, A] first appearance
    vel = torch.gather(
        scenes.agent_velocity_mps[:, :, :F], 2, first_idx[..., None, None].expand(-1, -1, 1, 2)
    )
    speed = torch.hypot(vel[..., 0, 0], vel[..., 0, 1])
    cls = scenes.agent_class
    is_agent = torch.zeros_like(cls, dtype=torch.bool)
    for c in schema.AGENT_CLASSES:
        is_agent = is_agent | (cls == int(c))
    stopped = ~is_agent | (speed <= STOPPED_EGO_SPEED_MPS)
    radius = torch.hypot(size[..., 0], size[..., 1]) / 2.0
    # polygons
    Q = scenes.polygon_xy.shape[1]
    poly_xy = scenes.polygon_xy  # global; shifted to the local frame vertex by vertex where used
    poly_valid = scenes.polygon_layer >= 0
    polygons = area_polygons.PolygonSet.build(
        poly_xy, scenes.polygon_num_vertices, poly_valid, origin=origin, summarise=summarise
    )
    # centerline
    centerline = scenes.centerline[..., :2] - origin[:, None, :]
    has_line = centerline.shape[1] >= 2
    line_project = (
        PolylineIndex.build(centerline, scenes.centerline_valid, PROJECT_GROUP) if has_line else None
    )
    line_within = (
        PolylineIndex.build(centerline, scenes.centerline_valid, WITHIN_GROUP)
        if has_line and version == "v2"
        else None
    )
    # traffic lights: on-route red lane connectors
    L = scenes.light_polygon_index.shape[1]
    V = poly_xy.shape[2]
    li = scenes.light_polygon_index.clamp(min=0, max=max(Q - 1, 0))  # [B, L]
    if L and Q:
        lxy = torch.gather(poly_xy, 1, li[..., None, None].expand(B, L, V, 2)) - origin[:, None, None, :]
        lnv = torch.gather(scenes.polygon_num_vertices, 1, li)
        on_route = torch.gather(scenes.polygon_on_route, 1, li)
    else:
        lxy = poly_xy.new_zeros(B, L, V, 2)
        lnv = torch.zeros(B, L, dtype=torch.int64, device=origin.device)
        on_route = torch.zeros(B, L, dtype=torch.bool, device=origin.device)
    # light polygons only need their real vertices: cut the padding shared by all of them
    V = min(max(int(lnv.max()), 1), V) if lnv.numel() else V
    lxy = lxy[:, :, :V]  # [B, L, V', 2]
    idx = torch.arange(V, device=origin.device)
    nxt = torch.where(idx + 1 < lnv[..., None], idx + 1, torch.zeros_like(idx))
    lend = torch.gather(lxy, 2, nxt[..., None].expand(B, L, V, 2))
    ledge_ok = idx < lnv[..., None]
    inf = torch.tensor(float("inf"), dtype=lxy.dtype, device=lxy.device)
    lo = torch.where(ledge_ok[..., None], lxy, inf).amin(2)
    hi = torch.where(ledge_ok[..., None], lxy, -inf).amax(2)
    active = scenes.light_red[:, :, :NUM_STATES] & (scenes.light_valid & on_route & (lnv > 0))[..., None]
    return MetricContext(
        version=version,
        origin=origin,
        agent_obb=obb,
        agent_present=present,
        agent_radius=radius,
        agent_is_agent=is_agent,
        agent_stopped=stopped,
        polygons=polygons,
        polygon_layer=scenes.polygon_layer,
        polygon_on_route=scenes.polygon_on_route & poly_valid,
        centerline=centerline,
        centerline_valid=scenes.centerline_valid,
        centerline_project=line_project,
        centerline_within=line_within,
        light_start=lxy,
        light_end=lend,
        light_edge_valid=ledge_ok,
        light_box=torch.cat([lo, hi], -1),
        light_active=active,
    )


# --------------------------------------------------------------------------------------------------
# collisions
def _relative_angle(pose: torch.Tensor, cx: torch.Tensor, cy: torch.Tensor) -> torch.Tensor:
    """nuPlan's ``get_agent_relative_angle``: arccos(heading . unit(agent - ego)); NaN when coincident."""
    vx, vy = cx - pose[..., 0], cy - pose[..., 1]
    norm = torch.hypot(vx, vy)
    return torch.arccos(torch.cos(pose[..., 2]) * (vx / norm) + torch.sin(pose[..., 2]) * (vy / norm))


def _take_baf(x: torch.Tensor, b: torch.Tensor, a: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """``x[b, a, f]`` for ``x [B, A, F]`` and int64 indices of one shape, as one flat ``index_select``."""
    B, A, F = x.shape
    flat = ((b * A + a) * F + f).reshape(-1)
    return torch.index_select(x.reshape(B * A * F), 0, flat).reshape(b.shape)


def _agent_obb_at(ctx: MetricContext, scene_index: torch.Tensor, frame: torch.Tensor) -> OBB:
    """Every agent's box of each row's scene at a per-(row, agent) frame.

    Shapes:
        scene_index [n], frame int64 [n, A] -> OBB fields [n, A]
    """
    o = ctx.agent_obb
    n, A = frame.shape
    b = scene_index[:, None].expand(n, A)
    a = torch.arange(A, device=frame.device)[None].expand(n, A)
    return OBB(
        *(_take_baf(x, b, a, frame) for x in (o.cx, o.cy, o.cos, o.sin, o.half_length, o.half_width)),
    )


def _contact_hits(
    ego: OBB, scene_index: torch.Tensor, frames: torch.Tensor, ctx: MetricContext
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(row, column, agent) of every ego box (at column ``m``) that intersects an agent's box (at
    ``frames[m]``); exact test only on close pairs.

    Three levels: (row, agent) pairs whose centre bounding boxes over all frames are within reach, then
    (row, frame, agent) triples whose centres are within the sum of the bounding radii, then the
    separating-axis test. The first two levels only skip pairs that cannot touch.

    Shapes:
        ego fields [n, M], frames int64 [M] -> row, column, agent int64 [H]
    """
    o = ctx.agent_obb
    n, M, A = scene_index.shape[0], frames.shape[0], o.cx.shape[1]
    device = frames.device
    none = torch.zeros(0, dtype=torch.int64, device=device)
    if A == 0 or n == 0:
        return none, none, none
    ego_r = math.hypot(geometry.EGO_HALF_LENGTH_M, geometry.EGO_HALF_WIDTH_M)
    # level 1: (row, agent) bounding boxes of the centres over the frames, with a margin
    present_f = ctx.agent_present[:, :, frames]  # [B, A, M]
    inf = torch.tensor(float("inf"), dtype=o.cx.dtype, device=device)
    acx, acy = o.cx[:, :, frames], o.cy[:, :, frames]  # [B, A, M]
    a_lo = torch.stack([torch.where(present_f, c, inf).amin(-1) for c in (acx, acy)], -1)  # [B, A, 2]
    a_hi = torch.stack([torch.where(present_f, c, -inf).amax(-1) for c in (acx, acy)], -1)
    e_lo = torch.stack([ego.cx.amin(-1), ego.cy.amin(-1)], -1)  # [n, 2]
    e_hi = torch.stack([ego.cx.amax(-1), ego.cy.amax(-1)], -1)
    slack = (ego_r + ctx.agent_radius + 1e-6) * (1 + 1e-9) + 1e-6  # [B, A], above `reach` below
    gap = torch.maximum(a_lo[scene_index] - e_hi[:, None], e_lo[:, None] - a_hi[scene_index])  # [n, A, 2]
    r, a = (gap.amax(-1) <= slack[scene_index]).nonzero(as_tuple=True)  # [P]
    if r.numel() == 0:
        return none, none, none
    b = scene_index[r]
    # level 2: centre distance within the sum of the bounding radii
    reach = (ego_r + ctx.agent_radius[b, a] + 1e-6)[:, None]  # [P, 1]
    ba = b * A + a

    def pair_rows(x):  # [B, A, M] -> [P, M]
        return torch.index_select(x.reshape(-1, M), 0, ba)

    dx = pair_rows(acx) - torch.index_select(ego.cx, 0, r)  # [P, M]
    dy = pair_rows(acy) - torch.index_select(ego.cy, 0, r)
    p, m = (pair_rows(present_f) & (dx * dx + dy * dy <= reach * reach)).nonzero(as_tuple=True)
    if p.numel() == 0:
        return none, none, none
    rp, ap, bp, fp = r[p], a[p], b[p], frames[m]
    e = OBB(ego.cx[rp, m], ego.cy[rp, m], ego.cos[rp, m], ego.sin[rp, m], ego.half_length, ego.half_width)
    g = OBB(
        *(_take_baf(x, bp, ap, fp) for x in (o.cx, o.cy, o.cos, o.sin, o.half_length, o.half_width)),
    )
    hit = geometry.obb_intersects(e, g).nonzero().flatten()
    return rp[hit], m[hit], ap[hit]


def _contacts(ego: OBB, scene_index: torch.Tensor, frames: torch.Tensor, ctx: MetricContext) -> torch.Tensor:
    """Dense `_contact_hits`: ego fields [n, M], frames int64 [M] -> contact bool [n, M, A]."""
    r, m, a = _contact_hits(ego, scene_index, frames, ctx)
    contact = torch.zeros(
        scene_index.shape[0],
        frames.shape[0],
        ctx.agent_obb.cx.shape[1],
        dtype=torch.bool,
        device=frames.device,
    )
    contact[r, m, a] = True
    return contact


def _first_hit(
    row: torch.Tensor, column: torch.Tensor, agent: torch.Tensor, n: int, A: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """First column of each (row, agent)'s hits and whether there is one -> int64 [n, A] (0 when none),
    bool [n, A]."""
    big = torch.iinfo(torch.int64).max
    first = torch.full((n * A,), big, dtype=torch.int64, device=row.device)
    first = first.scatter_reduce(0, row * A + agent, column, reduce="amin").reshape(n, A)
    hit = first < big
    return torch.where(hit, first, torch.zeros_like(first)), hit


def ego_contacts(
    ego: OBB, scene_index: torch.Tensor, ctx: MetricContext
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(row, step, agent) of every step's ego box touching an agent's box of the same step (NC's
    contacts, and TTC's unprojected ones).

    Shapes:
        ego fields [n, 41] -> row, step, agent int64 [H]
    """
    return _contact_hits(ego, scene_index, torch.arange(ego.cx.shape[1], device=ego.cx.device), ctx)


def no_at_fault_collision(
    states: torch.Tensor,
    areas: torch.Tensor,
    scene_index: torch.Tensor,
    ctx: MetricContext,
    *,
    ego: OBB | None = None,
    contacts: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """NC in {0, 0.5, 1} and the step of the first at-fault collision (inf when none).

    Each track's first contact decides: not at fault (ego stopped, rear hit, lateral hit outside multiple
    lanes / non-drivable area) ignores the track afterwards; at fault gives 0 (agents) or 0.5 (static
    objects). ``ego`` and ``contacts`` (`ego_contacts`) may be passed when already computed.

    Shapes:
        states [n, 41, 11], areas bool [n, 41, 3] -> nc [n], collision_time_idx [n]
    """
    n = states.shape[0]
    ego = geometry.ego_obb(states[..., :3]) if ego is None else ego
    A = ctx.agent_obb.cx.shape[1]
    if contacts is None:
        contacts = ego_contacts(ego, scene_index, ctx)
    t_first, hit = _first_hit(*contacts, n, A)  # [n, A]
    if A == 0:
        return states.new_ones(n), states.new_full((n,), math.inf)
    rows = torch.arange(n, device=states.device)[:, None].expand(n, A)
    st = states[rows, t_first]  # [n, A, 11]
    speed = torch.hypot(st[..., 3], st[..., 4])
    g = _agent_obb_at(ctx, scene_index, t_first)  # [n, A]
    angle = _relative_angle(st[..., :3], g.cx, g.cy)
    cos, sin = torch.cos(st[..., 2]), torch.sin(st[..., 2])
    front = geometry.EGO_REAR_AXLE_TO_CENTER_M + geometry.EGO_HALF_LENGTH_M
    bumper = OBB(st[..., 0] + front * cos, st[..., 1] + front * sin, cos, sin, 0.0, geometry.EGO_HALF_WIDTH_M)
    front_hit = geometry.obb_intersects(bumper, g)
    ml_nd = (
        areas[rows, t_first, EgoAreaIndex.MULTIPLE_LANES]
        | areas[rows, t_first, EgoAreaIndex.NON_DRIVABLE_AREA]
    )
    ego_stopped = speed <= STOPPED_EGO_SPEED_MPS
    track_stopped = ctx.agent_stopped[scene_index]
    rear = angle > math.radians(BEHIND_DEG)
    at_fault = hit & ~ego_stopped & (track_stopped | (~rear & (front_hit | ml_nd)))
    value = torch.where(ctx.agent_is_agent[scene_index], 0.0, 0.5).to(states.dtype)
    nc = torch.where(at_fault, value, torch.ones_like(value)).amin(-1)
    t = torch.where(at_fault, t_first.to(states.dtype), torch.full_like(value, math.inf)).amin(-1)
    return nc, t


def time_to_collision(
    states: torch.Tensor,
    areas: torch.Tensor,
    rear_in_intersection: torch.Tensor,
    scene_index: torch.Tensor,
    ctx: MetricContext,
    *,
    ego: OBB | None = None,
    contacts: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """TTC in {0, 1} and the first violating step (inf when none).

    The ego box at step i is moved along its heading by speed x {0, 0.3, 0.6, 0.9} s and tested against
    frame i + k; each track's first hit in (i, k) order decides (v1 steps 0..40, v2 0..31). With
    ``contacts`` (`ego_contacts`: the unmoved boxes, offset 0) only the moved boxes are tested.

    Shapes:
        states [n, 41, 11], areas bool [n, 41, 3], rear_in_intersection bool [n, 41] -> ttc [n], idx [n]
    """
    n = states.shape[0]
    S = TTC_STEPS[ctx.version]
    K = len(TTC_OFFSETS)
    device = states.device
    st = states[:, :S]
    speed = torch.hypot(st[..., 3], st[..., 4])  # [n, S]
    if ego is None:
        ego = geometry.ego_obb(st[..., :3])
    else:  # the first S steps of the whole trajectory's boxes
        ego = OBB(*(x[:, :S] for x in (ego.cx, ego.cy, ego.cos, ego.sin)), ego.half_length, ego.half_width)
    k0 = 0 if contacts is None else 1  # the first offset tested here (offset 0 comes with the contacts)
    Kt = K - k0
    offs = torch.tensor(TTC_OFFSETS[k0:], dtype=states.dtype, device=device) * DT_S  # [Kt]
    shift = speed[..., None] * offs  # [n, S, Kt]
    proj = OBB(
        (ego.cx[..., None] + ego.cos[..., None] * shift).reshape(n, S * Kt),
        (ego.cy[..., None] + ego.sin[..., None] * shift).reshape(n, S * Kt),
        ego.cos[..., None].expand(n, S, Kt).reshape(n, S * Kt),
        ego.sin[..., None].expand(n, S, Kt).reshape(n, S * Kt),
        ego.half_length,
        ego.half_width,
    )
    steps = torch.arange(S, device=device)[:, None]
    frames = (steps + torch.tensor(TTC_OFFSETS, device=device)).reshape(-1)  # [S * K], column j = i K + k
    A = ctx.agent_obb.cx.shape[1]
    if A == 0:
        return states.new_ones(n), states.new_full((n,), math.inf)
    tested = (steps + torch.tensor(TTC_OFFSETS[k0:], device=device)).reshape(-1)  # [S * Kt]
    r, jt, a = _contact_hits(proj, scene_index, tested, ctx)  # [H]
    j = torch.div(jt, Kt, rounding_mode="floor") * K + jt % Kt + k0  # column in (i, k) order
    if contacts is not None:
        r0, m0, a0 = contacts
        sel = (m0 < S).nonzero().flatten()
        r, j, a = torch.cat([r0[sel], r]), torch.cat([m0[sel] * K, j]), torch.cat([a0[sel], a])
    moving = (speed >= STOPPED_TTC_SPEED_MPS).reshape(-1)  # [n * S]
    keep = torch.index_select(moving, 0, r * S + torch.div(j, K, rounding_mode="floor")).nonzero().flatten()
    j_first, hit = _first_hit(r[keep], j[keep], a[keep], n, A)  # [n, A]
    i_first = torch.div(j_first, K, rounding_mode="floor")
    rows = torch.arange(n, device=device)[:, None].expand(n, A)
    pose = st[rows, i_first, :3]
    g = _agent_obb_at(ctx, scene_index, frames[j_first])  # [n, A]
    angle = _relative_angle(pose, g.cx, g.cy)
    flags = (
        areas[rows, i_first, EgoAreaIndex.MULTIPLE_LANES]
        | areas[rows, i_first, EgoAreaIndex.NON_DRIVABLE_AREA]
    )
    flags = flags | rear_in_intersection[rows, i_first]
    ahead = angle < math.radians(AHEAD_DEG)
    behind = angle > math.radians(BEHIND_DEG)
    violation = hit & (ahead | (flags & ~behind))
    ttc = torch.where(violation.any(-1), 0.0, 1.0).to(states.dtype)
    idx = torch.where(violation, i_first.to(states.dtype), torch.full_like(pose[..., 0], math.inf)).amin(-1)
    return ttc, idx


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

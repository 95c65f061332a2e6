"""NC and TTC: ego-agent box contacts, the at-fault rules and the time-to-collision projection (pure torch).

Both read the per-scene agent boxes of a `context.MetricContext` and the rows' ego boxes. Contacts are found
in three levels (`_contact_hits`: per (row, agent) reach, per-frame centre distance, then the exact
separating-axis test), so only pairs that cannot touch are skipped. Each track's first contact decides NC;
TTC moves every step's box 0.3, 0.6 and 0.9 s along its heading and tests it against those frames.

Example:
    >>> from explorevla_rl.scenes.scene import stack_scenes
    >>> from explorevla_rl.scenes.synthetic import generate_scene
    >>> from explorevla_rl.scoring import metrics
    >>> from explorevla_rl.scoring.pipeline import ego_state
    >>> scenes = stack_scenes([generate_scene(seed=0, road_type="straight", image_hw=(8, 8))])
    >>> ctx = metrics.build_context(scenes, version="v1")
    >>> stay = ego_state(scenes, -1)[:, None, :].expand(1, 41, 11).clone()  # the ego standing at t0
    >>> stay[..., :2] -= ctx.origin[:, None, :]  # the context's local frame
    >>> stay[..., 3:5] = 0.0  # stopped: a stopped ego is never at fault
    >>> areas, _, _ = metrics.ego_areas(stay, torch.tensor([0]), ctx)
    >>> no_at_fault_collision(stay, areas, torch.tensor([0]), ctx)[0].tolist()
    [1.0]
"""

from __future__ import annotations

import math

import torch

from explorevla_rl.scoring import geometry
from explorevla_rl.scoring.area_flags import EgoAreaIndex
from explorevla_rl.scoring.context import STOPPED_EGO_SPEED_MPS, MetricContext
from explorevla_rl.scoring.geometry import OBB
from explorevla_rl.scoring.simulation import DT_S

__all__ = ["ego_contacts", "no_at_fault_collision", "time_to_collision"]

STOPPED_TTC_SPEED_MPS = 5e-3  # TTC: steps below 0.005 m/s are skipped
AHEAD_DEG, BEHIND_DEG = 30.0, 150.0
TTC_OFFSETS = (0, 3, 6, 9)  # projection steps (x 0.1 s)
TTC_STEPS = {"v1": 41, "v2": 32}  # v1 steps 0..40, v2 0..31 (num_poses - 9)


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
    frame i + k; each track's first hit in (i, k) order decides (v1 steps 0..40, v2 0..31, or every step
    of shorter rows: the closed-loop world tests one state at a time against agent boxes it projects).
    With ``contacts`` (`ego_contacts`: the unmoved boxes, offset 0) only the moved boxes are tested.

    Shapes:
        states [n, 41, 11], areas bool [n, 41, 3], rear_in_intersection bool [n, 41] -> ttc [n], idx [n]
    """
    n = states.shape[0]
    S = min(TTC_STEPS[ctx.version], states.shape[1])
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

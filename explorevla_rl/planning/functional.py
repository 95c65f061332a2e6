"""Pure math of the PDM-Closed planner: paths, IDM, the shared lead record and planar distances.

Everything is batched torch and keeps the device and dtype of its inputs (float64 for global
coordinates). Nothing here knows about scenes: `explorevla_rl.planning.observation` and
`explorevla_rl.planning.unroll` compose these functions.

Paths follow NAVSIM's ``PDMPath``: per-vertex poses, progress = cumulative vertex distance (duplicated
vertices give zero-length steps), headings unwrapped along the vertices, linear interpolation over
progress with the query clipped to ``[1e-5, length]`` and NaN replaced by 0.

Example:
    >>> import torch
    >>> from explorevla_rl.planning import functional as F
    >>> poses = torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 0.0, 0.0]], dtype=torch.float64)
    >>> path = F.make_path(poses, torch.ones(3, dtype=torch.bool))
    >>> path.length_m.item(), F.path_interpolate(path, torch.tensor([12.5], dtype=torch.float64)).tolist()
    (20.0, [[12.5, 0.0, 0.0]])
    >>> F.path_project(path, torch.tensor([[3.0, 4.0]], dtype=torch.float64)).tolist()
    [3.0]
    >>> s, v = F.idm_step(torch.tensor(0.0), torch.tensor(10.0), lead_s_m=torch.tensor(100.0),
    ...                   lead_v_mps=torch.tensor(0.0), lead_rear_m=torch.tensor(2.588),
    ...                   target_mps=torch.tensor(15.0), dt_s=0.1)
    >>> round(s.item(), 6), round(v.item(), 6)
    (1.0, 10.122647)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from explorevla_rl.angles import wrap_angle
from explorevla_rl.scoring.trajectory import unwrap_angles

__all__ = [
    "IDM_ACCEL_EXPONENT",
    "IDM_ACCEL_MAX_MPS2",
    "IDM_DECEL_MAX_MPS2",
    "IDM_HEADWAY_S",
    "IDM_MIN_GAP_M",
    "Path",
    "forecast_centers",
    "idm_step",
    "make_path",
    "offset_poses",
    "path_interpolate",
    "path_project",
    "path_rows",
    "points_in_polygon",
    "polygon_centroid",
    "polygon_distance",
    "polygon_edges",
    "polyline_polygon_within",
    "segment_distance",
    "shared_record_fill",
]

# IDM of PDM-Closed (``BatchIDMPolicy`` as configured by NAVSIM's metric caching)
IDM_MIN_GAP_M = 1.0
IDM_HEADWAY_S = 1.5
IDM_ACCEL_MAX_MPS2 = 1.5
IDM_DECEL_MAX_MPS2 = 3.0
IDM_ACCEL_EXPONENT = 10  # not the textbook 4
INTERP_MIN_PROGRESS_M = 1e-5  # ``PDMPath.interpolate`` clips queries to [1e-5, length]


# --------------------------------------------------------------------------------------------------
# paths
class Path(NamedTuple):
    """A batch of discrete paths (padded; padding repeats the last real vertex).

    Shapes:
        xy [..., C, 2]; heading_rad [..., C] (unwrapped); progress_m [..., C]; num_vertices int64 [...];
        length_m [...]

    Example:
        >>> poses = torch.tensor([[0.0, 0.0, 3.1], [1.0, 0.0, -3.1]], dtype=torch.float64)
        >>> p = make_path(poses, torch.ones(2, dtype=torch.bool))
        >>> [round(h, 4) for h in p.heading_rad.tolist()], p.num_vertices.item()
        ([3.1, 3.1832], 2)
    """

    xy: Tensor
    heading_rad: Tensor
    progress_m: Tensor
    num_vertices: Tensor
    length_m: Tensor


def make_path(poses: Tensor, valid: Tensor) -> Path:
    """Build paths from per-vertex poses; the first ``valid.sum(-1)`` vertices are the real ones.

    Shapes:
        poses [..., C, 3] (x_m, y_m, heading_rad), valid bool [..., C] (a prefix) -> `Path`
    """
    n = valid.sum(-1).clamp(min=1)  # [...]
    C = poses.shape[-2]
    idx = torch.arange(C, device=poses.device)
    take = torch.minimum(idx, (n - 1)[..., None])  # [..., C]: padding repeats the last real vertex
    poses = torch.gather(poses, -2, take[..., None].expand(*take.shape, 3))
    xy = poses[..., :2]
    step = torch.linalg.vector_norm(xy[..., 1:, :] - xy[..., :-1, :], dim=-1)  # [..., C-1]
    progress = torch.cat([step.new_zeros(*step.shape[:-1], 1), torch.cumsum(step, -1)], -1)
    heading = unwrap_angles(poses[..., 2]) if C > 1 else poses[..., 2]
    return Path(xy, heading, progress, n, progress[..., -1])


def offset_poses(poses: Tensor, offsets_m: Tensor) -> Tensor:
    """Move every pose by ``offset`` along ``heading + pi/2`` (positive = left); headings are kept.

    Shapes:
        poses [..., C, 3], offsets_m [O] -> [..., O, C, 3]
    """
    off = offsets_m.to(poses)[:, None]  # [O, 1]
    p = poses[..., None, :, :]  # [..., 1, C, 3]
    x = p[..., 0] - off * torch.sin(p[..., 2])
    y = p[..., 1] + off * torch.cos(p[..., 2])
    return torch.stack([x, y, p[..., 2].expand_as(x)], -1)


def path_rows(path: Path, index: Tensor) -> Path:
    """The paths at flat ``index`` into the path batch's leading dims (``[...]`` flattened)."""
    C = path.xy.shape[-2]
    return Path(
        path.xy.reshape(-1, C, 2).index_select(0, index),
        path.heading_rad.reshape(-1, C).index_select(0, index),
        path.progress_m.reshape(-1, C).index_select(0, index),
        path.num_vertices.reshape(-1).index_select(0, index),
        path.length_m.reshape(-1).index_select(0, index),
    )


def path_interpolate(path: Path, progress_m: Tensor) -> Tensor:
    """Poses at arc lengths ``progress_m`` (clipped to ``[1e-5, length]``), as ``PDMPath.interpolate``.

    x, y and the unwrapped heading are linear in progress between the bracketing vertices (SciPy's
    ``interp1d`` rule: the first vertex with progress >= s closes the segment); the heading is wrapped;
    NaN (a zero-length bracket) becomes 0.

    Shapes:
        path leading dims [...], progress_m [..., K] -> [..., K, 3]
    """
    s = torch.minimum(progress_m.clamp(min=INTERP_MIN_PROGRESS_M), path.length_m[..., None])
    hi = torch.searchsorted(path.progress_m.contiguous(), s.contiguous(), side="left")
    hi = torch.minimum(hi.clamp(min=1), (path.num_vertices - 1).clamp(min=1)[..., None])
    C = path.xy.shape[-2]
    if C == 1:
        out = torch.cat([path.xy, path.heading_rad[..., None]], -1).expand(*s.shape, 3)
        return torch.nan_to_num(out.clone(), nan=0.0)
    lo = hi - 1
    p_lo, p_hi = torch.gather(path.progress_m, -1, lo), torch.gather(path.progress_m, -1, hi)
    values = torch.cat([path.xy, path.heading_rad[..., None]], -1)  # [..., C, 3]
    v_lo = torch.gather(values, -2, lo[..., None].expand(*lo.shape, 3))
    v_hi = torch.gather(values, -2, hi[..., None].expand(*hi.shape, 3))
    slope = (v_hi - v_lo) / (p_hi - p_lo)[..., None]
    out = slope * (s - p_lo)[..., None] + v_lo
    out = torch.cat([out[..., :2], wrap_angle(out[..., 2:])], -1)
    return torch.nan_to_num(out, nan=0.0)


def path_project(path: Path, points: Tensor) -> Tensor:
    """Arc length of the closest point of each path to each point (shapely ``LineString.project``).

    The first segment at minimal distance wins (GEOS keeps a strict minimum).

    Shapes:
        path leading dims [...], points [..., K, 2] -> [..., K]
    """
    a, b = path.xy[..., :-1, :], path.xy[..., 1:, :]  # [..., C-1, 2]
    if a.shape[-2] == 0:
        return points.new_zeros(points.shape[:-1])
    d = (b - a)[..., None, :, :]  # [..., 1, S, 2]
    rel = points[..., :, None, :] - a[..., None, :, :]  # [..., K, S, 2]
    len2 = (d * d).sum(-1)  # [..., 1, S]
    t = torch.where(len2 > 0, (rel * d).sum(-1) / torch.where(len2 > 0, len2, 1.0), 0.0).clamp(0.0, 1.0)
    dist2 = ((rel - t[..., None] * d) ** 2).sum(-1)  # [..., K, S]
    S = a.shape[-2]
    seg_ok = torch.arange(S, device=points.device) < (path.num_vertices - 1)[..., None]  # [..., S]
    dist2 = torch.where(seg_ok[..., None, :], dist2, torch.full_like(dist2, math.inf))
    j = dist2.argmin(-1)  # [..., K]
    tj = torch.gather(t, -1, j[..., None])[..., 0]
    seg_len = torch.sqrt(len2[..., 0, :]).expand(*j.shape[:-1], S)
    return torch.gather(path.progress_m[..., :-1].expand_as(seg_len), -1, j) + tj * torch.gather(
        seg_len, -1, j
    )


# --------------------------------------------------------------------------------------------------
# IDM and the lead record
def idm_step(
    progress_m: Tensor,
    speed_mps: Tensor,
    *,
    lead_s_m: Tensor,
    lead_v_mps: Tensor,
    lead_rear_m: Tensor,
    target_mps: Tensor,
    dt_s: float,
) -> tuple[Tensor, Tensor]:
    """One explicit-Euler IDM step of PDM-Closed (``BatchIDMPolicy.propagate``, exponent 10).

    ``s* = s0 + v T + v (v - v_lead) / (2 sqrt(a b))``, ``gap = max(s_lead - s - l_rear, s0)``,
    ``a = clip(a_max (1 - (v / v_target)^10 - (s* / gap)^2), -b, a_max)``; progress advances with the
    old speed. ``dt_s`` is the step (PDM-Closed: `planning.observation.DT_S`).

    Shapes:
        all tensors broadcast together -> (progress_m, speed_mps) of the broadcast shape
    """
    s_star = (
        IDM_MIN_GAP_M
        + speed_mps * IDM_HEADWAY_S
        + speed_mps * (speed_mps - lead_v_mps) / (2.0 * math.sqrt(IDM_ACCEL_MAX_MPS2 * IDM_DECEL_MAX_MPS2))
    )
    gap = torch.clamp(lead_s_m - progress_m - lead_rear_m, min=IDM_MIN_GAP_M)
    accel = IDM_ACCEL_MAX_MPS2 * (1.0 - (speed_mps / target_mps) ** IDM_ACCEL_EXPONENT - (s_star / gap) ** 2)
    accel = accel.clamp(-IDM_DECEL_MAX_MPS2, IDM_ACCEL_MAX_MPS2)
    return progress_m + dt_s * speed_mps, speed_mps + dt_s * accel


def shared_record_fill(is_set: Tensor, value: Tensor, *, shared: bool = True) -> Tensor:
    """What each proposal reads from a record field written in proposal order (NAVSIM's lead quirk).

    NAVSIM keeps one zero-initialised lead record per (path, step) and overwrites it proposal by
    proposal; a proposal whose branch does not set a field receives the value the last earlier proposal
    wrote (or 0). With ``shared=False`` every proposal has its own fresh record (unset fields are 0).

    Shapes:
        is_set bool [..., P], value [..., P] -> [..., P]

    Example:
        >>> is_set = torch.tensor([False, True, False, True, False])
        >>> shared_record_fill(is_set, torch.tensor([9.0, 1.0, 9.0, 2.0, 9.0])).tolist()
        [0.0, 1.0, 1.0, 2.0, 2.0]
    """
    if not shared:
        return torch.where(is_set, value, torch.zeros_like(value))
    P = is_set.shape[-1]
    idx = torch.where(
        is_set, torch.arange(P, device=is_set.device), torch.full_like(is_set, -1, dtype=torch.long)
    )
    last = torch.cummax(idx, dim=-1).values
    filled = torch.gather(value, -1, last.clamp(min=0))
    return torch.where(last >= 0, filled, torch.zeros_like(filled))


# --------------------------------------------------------------------------------------------------
# forecast
def forecast_centers(center_xy: Tensor, heading_rad: Tensor, velocity_mps: Tensor, times_s: Tensor) -> Tensor:
    """Constant-velocity forecast along the box axis (``PDMObjectManager``): ``c + t |v| (cos, sin)(psi)``.

    ``psi`` is the box heading, or heading + pi when the velocity points backwards
    (``|wrap(heading - atan2(v_y, v_x))| >= pi/2``).

    Shapes:
        center_xy [..., 2], heading_rad [...], velocity_mps [..., 2], times_s [F] -> [..., F, 2]
    """
    speed = torch.linalg.vector_norm(velocity_mps, dim=-1)
    course = torch.atan2(velocity_mps[..., 1], velocity_mps[..., 0])
    backwards = wrap_angle(heading_rad - course).abs() >= math.pi / 2
    psi = torch.where(backwards, heading_rad + math.pi, heading_rad)
    step = (speed * torch.cos(psi))[..., None], (speed * torch.sin(psi))[..., None]
    t = times_s.to(center_xy)
    return torch.stack([center_xy[..., None, 0] + t * step[0], center_xy[..., None, 1] + t * step[1]], -1)


# --------------------------------------------------------------------------------------------------
# planar distances (polygons are padded rings [..., V, 2] with a vertex count)
def polygon_edges(poly: Tensor, num_vertices: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Edge starts, ends and validity of padded rings.

    Shapes:
        poly [..., V, 2], num_vertices [...] -> start [..., V, 2], end [..., V, 2], valid bool [..., V]
    """
    V = poly.shape[-2]
    idx = torch.arange(V, device=poly.device)
    n = num_vertices.expand(poly.shape[:-2])[..., None]
    nxt = torch.where(idx + 1 < n, idx + 1, torch.zeros_like(idx + 1))
    end = torch.gather(poly, -2, nxt[..., None].expand(*nxt.shape, 2))
    return poly, end, idx < n


def _point_segment_sq(px: Tensor, py: Tensor, ax: Tensor, ay: Tensor, dx: Tensor, dy: Tensor) -> Tensor:
    """Squared distance of points to segments ``a + t d``, t in [0, 1] (components broadcast)."""
    len2 = dx * dx + dy * dy
    rx, ry = px - ax, py - ay
    t = torch.where(len2 > 0, (rx * dx + ry * dy) / torch.where(len2 > 0, len2, 1.0), 0.0).clamp(0.0, 1.0)
    ex, ey = rx - t * dx, ry - t * dy
    return ex * ex + ey * ey


def _cross(o: Tensor, a: Tensor, b: Tensor) -> Tensor:
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (
        b[..., 0] - o[..., 0]
    )


def segment_distance(a0: Tensor, a1: Tensor, b0: Tensor, b1: Tensor) -> Tensor:
    """Distance between segments (0 when they cross or touch). Shapes: [..., 2] each -> [...]."""
    d1, d2 = _cross(b0, b1, a0), _cross(b0, b1, a1)
    d3, d4 = _cross(a0, a1, b0), _cross(a0, a1, b1)
    crossing = (d1 * d2 < 0) & (d3 * d4 < 0)
    ax, ay, bx, by = a0[..., 0], a0[..., 1], b0[..., 0], b0[..., 1]
    adx, ady = a1[..., 0] - ax, a1[..., 1] - ay
    bdx, bdy = b1[..., 0] - bx, b1[..., 1] - by
    sq = torch.minimum(
        torch.minimum(
            _point_segment_sq(ax, ay, bx, by, bdx, bdy),
            _point_segment_sq(ax + adx, ay + ady, bx, by, bdx, bdy),
        ),
        torch.minimum(
            _point_segment_sq(bx, by, ax, ay, adx, ady),
            _point_segment_sq(bx + bdx, by + bdy, ax, ay, adx, ady),
        ),
    )
    return torch.where(crossing, torch.zeros_like(sq), torch.sqrt(sq))


def points_in_polygon(points: Tensor, poly: Tensor, num_vertices: Tensor) -> Tensor:
    """Even-odd point-in-polygon test (points on the boundary are handled by the distance callers).

    Shapes:
        points [..., K, 2], poly [..., V, 2], num_vertices [...] -> bool [..., K]
    """
    start, end, valid = polygon_edges(poly, num_vertices)
    px, py = points[..., :, None, 0], points[..., :, None, 1]  # [..., K, 1]
    ax, ay = start[..., None, :, 0], start[..., None, :, 1]  # [..., 1, V]
    bx, by = end[..., None, :, 0], end[..., None, :, 1]
    straddle = (ay > py) != (by > py)
    dy = torch.where(by == ay, torch.ones_like(by), by - ay)
    x_at = ax + (py - ay) * (bx - ax) / dy
    cross = straddle & (px < x_at) & valid[..., None, :]
    return (cross.sum(-1) % 2) == 1


def polygon_distance(a: Tensor, na: Tensor, b: Tensor, nb: Tensor) -> Tensor:
    """Distance between two polygons' areas (shapely ``distance``: 0 when they intersect or nest).

    Shapes:
        a [..., Va, 2], na [...], b [..., Vb, 2], nb [...] -> [...]
    """
    sa, ea, va = polygon_edges(a, na)
    sb, eb, vb = polygon_edges(b, nb)
    d = segment_distance(sa[..., :, None, :], ea[..., :, None, :], sb[..., None, :, :], eb[..., None, :, :])
    d = torch.where(va[..., :, None] & vb[..., None, :], d, torch.full_like(d, math.inf)).flatten(-2).amin(-1)
    a_in_b = points_in_polygon(a[..., :1, :], b, nb)[..., 0]
    b_in_a = points_in_polygon(b[..., :1, :], a, na)[..., 0]
    return torch.where(a_in_b | b_in_a, torch.zeros_like(d), d)


def polyline_polygon_within(
    line: Tensor, num_points: Tensor, poly: Tensor, num_vertices: Tensor, distance_m: float
) -> Tensor:
    """Whether a polyline (its first ``num_points >= 2`` vertices) comes within ``distance_m`` of a polygon.

    Either the polyline's first vertex lies inside the polygon, or some segment comes within
    ``distance_m`` of some edge (a polyline that enters, leaves or passes near the polygon); only segments
    whose bounding box, grown by ``distance_m``, meets the polygon's are measured.

    Shapes:
        line [P, C, 2] (C >= 2), num_points [P], poly [P, V, 2], num_vertices [P] -> bool [P]
    """
    sb, eb, vb = polygon_edges(poly, num_vertices)  # [P, V, 2]
    C = line.shape[-2]
    idx = torch.arange(C, device=line.device)
    inf = torch.tensor(math.inf, dtype=poly.dtype, device=poly.device)
    p_lo = torch.where(vb[..., None], poly, inf).amin(-2)  # [P, 2]
    p_hi = torch.where(vb[..., None], poly, -inf).amax(-2)
    hit = points_in_polygon(line[:, :1], poly, num_vertices)[:, 0]  # [P]
    a0, a1 = line[:, :-1], line[:, 1:]  # [P, S, 2]
    seg_ok = (idx[:-1] < (num_points - 1)[:, None]) & ~hit[:, None]
    s_lo, s_hi = torch.minimum(a0, a1) - distance_m, torch.maximum(a0, a1) + distance_m
    near = seg_ok & (s_lo <= p_hi[:, None]).all(-1) & (p_lo[:, None] <= s_hi).all(-1)  # [P, S]
    p, j = near.nonzero(as_tuple=True)
    d = segment_distance(a0[p, j][:, None], a1[p, j][:, None], sb[p], eb[p])  # [M, V]
    close = (torch.where(vb[p], d, torch.full_like(d, math.inf)) <= distance_m).any(-1)
    near_hit = torch.zeros(line.shape[0], dtype=torch.int32, device=line.device)
    return hit | (near_hit.index_add_(0, p, close.to(torch.int32)) > 0)


def polygon_centroid(poly: Tensor, num_vertices: Tensor) -> Tensor:
    """Area centroid of padded rings (shapely ``centroid``; the vertex mean for a degenerate ring).

    Shapes:
        poly [..., V, 2], num_vertices [...] -> [..., 2]
    """
    start, end, valid = polygon_edges(poly, num_vertices)
    origin = poly[..., :1, :]  # shift for accuracy with global coordinates
    s, e = start - origin, end - origin
    cross = torch.where(valid, s[..., 0] * e[..., 1] - e[..., 0] * s[..., 1], torch.zeros_like(s[..., 0]))
    area2 = cross.sum(-1)  # twice the signed area
    cx = ((s[..., 0] + e[..., 0]) * cross).sum(-1)
    cy = ((s[..., 1] + e[..., 1]) * cross).sum(-1)
    w = valid.to(poly.dtype)
    mean = (s * w[..., None]).sum(-2) / w.sum(-1, keepdim=True).clamp(min=1.0)
    ok = area2.abs() > 1e-12
    safe = torch.where(ok, area2, torch.ones_like(area2))
    cen = torch.stack([cx / (3.0 * safe), cy / (3.0 * safe)], -1)
    return torch.where(ok[..., None], cen, mean) + origin[..., 0, :]

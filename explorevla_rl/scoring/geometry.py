"""Batched planar geometry for the PDM scorer (pure torch, float64, any device).

Boxes are oriented rectangles given by centre, heading and half extents ("OBB"); intersection tests are
the separating-axis test with non-strict inequalities (touching counts, as shapely's ``intersects``).
Polygons are padded rings ``[..., V, 2]`` (padding repeats the last vertex, which adds zero-length edges).
Point-in-polygon is strict (a point on the boundary is outside, as GEOS ``contains`` / ``within``).

Example:
    >>> import torch
    >>> from explorevla_rl.scoring import geometry
    >>> corners, center = geometry.ego_footprint(torch.tensor([[0.0, 0.0, 0.0]], dtype=torch.float64))
    >>> corners[0].tolist()[0], center[0].tolist()
    ([4.049, 1.1485], [1.461, 0.0])
    >>> a = geometry.OBB.from_pose(torch.tensor([0.0, 0.0, 0.0]), 2.0, 2.0)
    >>> geometry.obb_intersects(a, geometry.OBB.from_pose(torch.tensor([2.0, 0.0, 0.0]), 2.0, 2.0)).item()
    True
    >>> geometry.obb_intersects(a, geometry.OBB.from_pose(torch.tensor([2.1, 0.0, 0.0]), 2.0, 2.0)).item()
    False
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = [
    "EGO_FRONT_LENGTH_M",
    "EGO_HALF_LENGTH_M",
    "EGO_HALF_WIDTH_M",
    "EGO_REAR_AXLE_TO_CENTER_M",
    "EGO_REAR_LENGTH_M",
    "EGO_WHEEL_BASE_M",
    "EGO_WIDTH_M",
    "OBB",
    "PolygonSet",
    "box_intersects_polygon",
    "ego_footprint",
    "ego_obb",
    "obb_intersects",
    "point_in_box",
    "points_in_polygon_set",
    "polyline_distance_within",
    "polyline_project",
    "segments_intersect",
]

# nuPlan's Pacifica (``get_pacifica_parameters``)
EGO_WIDTH_M = 1.1485 * 2.0
EGO_FRONT_LENGTH_M = 4.049
EGO_REAR_LENGTH_M = 1.127
EGO_WHEEL_BASE_M = 3.089
EGO_LENGTH_M = EGO_FRONT_LENGTH_M + EGO_REAR_LENGTH_M
EGO_HALF_LENGTH_M = EGO_LENGTH_M / 2.0
EGO_HALF_WIDTH_M = EGO_WIDTH_M / 2.0
EGO_REAR_AXLE_TO_CENTER_M = EGO_HALF_LENGTH_M - EGO_REAR_LENGTH_M


# --------------------------------------------------------------------------------------------------
# ego footprint
def ego_footprint(pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Corners ``FL, RL, RR, FR`` and box centre of the ego from rear-axle poses.

    Shapes:
        pose [..., 3] (x, y, heading) -> corners [..., 4, 2], center [..., 2]
    """
    cos, sin = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    cx = pose[..., 0] + EGO_REAR_AXLE_TO_CENTER_M * cos
    cy = pose[..., 1] + EGO_REAR_AXLE_TO_CENTER_M * sin
    hl, hw = EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M
    lon = (hl, -hl, -hl, hl)
    lat = (hw, hw, -hw, -hw)
    xs = [cx + lo * cos - la * sin for lo, la in zip(lon, lat)]
    ys = [cy + lo * sin + la * cos for lo, la in zip(lon, lat)]
    corners = torch.stack([torch.stack(xs, -1), torch.stack(ys, -1)], -1)  # [..., 4, 2]
    return corners, torch.stack([cx, cy], -1)


@dataclass
class OBB:
    """Oriented boxes: centre, unit heading vector and half extents (broadcastable tensors).

    Shapes:
        cx, cy, cos, sin, half_length, half_width [...]

    Example:
        >>> import torch
        >>> box = OBB.from_pose(torch.zeros(2, 3, dtype=torch.float64), 2.0, 1.0)
        >>> box.cx.shape
        torch.Size([2])
    """

    cx: torch.Tensor
    cy: torch.Tensor
    cos: torch.Tensor
    sin: torch.Tensor
    half_length: torch.Tensor | float
    half_width: torch.Tensor | float

    @classmethod
    def from_pose(cls, pose: torch.Tensor, length: torch.Tensor | float, width: torch.Tensor | float) -> OBB:
        """Box centred at ``pose[..., :2]`` with heading ``pose[..., 2]`` and full ``length`` x ``width``."""
        return cls(
            pose[..., 0],
            pose[..., 1],
            torch.cos(pose[..., 2]),
            torch.sin(pose[..., 2]),
            length / 2.0,
            width / 2.0,
        )

    def corners(self) -> torch.Tensor:
        """Corners FL, RL, RR, FR ``[..., 4, 2]``."""
        hl, hw = self.half_length, self.half_width
        out = []
        for lo, la in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
            x = self.cx + lo * hl * self.cos - la * hw * self.sin
            y = self.cy + lo * hl * self.sin + la * hw * self.cos
            out.append(torch.stack(torch.broadcast_tensors(x, y), -1))
        return torch.stack(out, -2)


def ego_obb(pose: torch.Tensor) -> OBB:
    """The ego box (Pacifica) from rear-axle poses ``[..., 3]``."""
    cos, sin = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    return OBB(
        pose[..., 0] + EGO_REAR_AXLE_TO_CENTER_M * cos,
        pose[..., 1] + EGO_REAR_AXLE_TO_CENTER_M * sin,
        cos,
        sin,
        EGO_HALF_LENGTH_M,
        EGO_HALF_WIDTH_M,
    )


def obb_intersects(a: OBB, b: OBB) -> torch.Tensor:
    """Separating-axis test of two oriented boxes; touching counts as intersecting.

    Degenerate boxes work too (a half extent of 0 is a segment, both 0 a point).

    Shapes:
        a, b broadcastable [...] -> bool [...]
    """
    dx, dy = b.cx - a.cx, b.cy - a.cy
    # |cos| of the angles between the four axes
    c_ff = (a.cos * b.cos + a.sin * b.sin).abs()  # a.f . b.f
    c_fl = (-a.cos * b.sin + a.sin * b.cos).abs()  # a.f . b.l
    c_lf = (-a.sin * b.cos + a.cos * b.sin).abs()  # a.l . b.f
    c_ll = (a.sin * b.sin + a.cos * b.cos).abs()  # a.l . b.l
    # axis a.f
    sep = (dx * a.cos + dy * a.sin).abs() > a.half_length + b.half_length * c_ff + b.half_width * c_fl
    # axis a.l
    sep = sep | ((-dx * a.sin + dy * a.cos).abs() > a.half_width + b.half_length * c_lf + b.half_width * c_ll)
    # axis b.f
    sep = sep | ((dx * b.cos + dy * b.sin).abs() > b.half_length + a.half_length * c_ff + a.half_width * c_lf)
    # axis b.l
    sep = sep | ((-dx * b.sin + dy * b.cos).abs() > b.half_width + a.half_length * c_fl + a.half_width * c_ll)
    return ~sep


def point_in_box(point: torch.Tensor, box: OBB) -> torch.Tensor:
    """Non-strict containment of points ``[..., 2]`` in boxes ``[...]`` -> bool ``[...]``."""
    dx, dy = point[..., 0] - box.cx, point[..., 1] - box.cy
    return ((dx * box.cos + dy * box.sin).abs() <= box.half_length) & (
        (-dx * box.sin + dy * box.cos).abs() <= box.half_width
    )


# --------------------------------------------------------------------------------------------------
# segments and general polygons
def _orient(ax, ay, bx, by, px, py) -> torch.Tensor:
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


def segments_intersect(
    p0: torch.Tensor, p1: torch.Tensor, q0: torch.Tensor, q1: torch.Tensor
) -> torch.Tensor:
    """Non-strict segment-segment intersection (shared end points and collinear overlaps count).

    Shapes:
        p0, p1, q0, q1 [..., 2] (broadcastable) -> bool [...]
    """
    o1 = _orient(p0[..., 0], p0[..., 1], p1[..., 0], p1[..., 1], q0[..., 0], q0[..., 1])
    o2 = _orient(p0[..., 0], p0[..., 1], p1[..., 0], p1[..., 1], q1[..., 0], q1[..., 1])
    o3 = _orient(q0[..., 0], q0[..., 1], q1[..., 0], q1[..., 1], p0[..., 0], p0[..., 1])
    o4 = _orient(q0[..., 0], q0[..., 1], q1[..., 0], q1[..., 1], p1[..., 0], p1[..., 1])
    straddle = (o1 * o2 <= 0) & (o3 * o4 <= 0)
    lo_p, hi_p = torch.minimum(p0, p1), torch.maximum(p0, p1)
    lo_q, hi_q = torch.minimum(q0, q1), torch.maximum(q0, q1)
    overlap = ((lo_p <= hi_q) & (lo_q <= hi_p)).all(-1)
    return straddle & overlap


def _ray_cross_and_boundary(px, py, ax, ay, bx, by) -> tuple[torch.Tensor, torch.Tensor]:
    """Crossings of the +x ray from p with edge a-b (PNPOLY rule) and whether p lies on the edge."""
    straddle = (ay > py) != (by > py)
    x_cross = ax + (py - ay) * (bx - ax) / torch.where(straddle, by - ay, torch.ones_like(ay))
    cross = straddle & (px < x_cross)
    on_line = _orient(ax, ay, bx, by, px, py) == 0
    on_edge = (
        on_line
        & (px >= torch.minimum(ax, bx))
        & (px <= torch.maximum(ax, bx))
        & (py >= torch.minimum(ay, by))
        & (py <= torch.maximum(ay, by))
    )
    return cross, on_edge


@dataclass
class PolygonSet:
    """Padded polygons of a batch of scenes, cut into bundles of a few consecutive edges for sparse tests.

    Shapes:
        edge_start, edge_end [B, U, E, 2]; bundle_polygon int64 [B, U]; bundle_box [B, U, 4] (xmin, ymin,
        xmax, ymax; empty for padding); num_polygons Q.

    Example:
        >>> import torch
        >>> square = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]], dtype=torch.float64)
        >>> ps = PolygonSet.build(square[None], torch.tensor([[4]]), torch.tensor([[True]]))
        >>> pts = torch.tensor([[[[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]]]], dtype=torch.float64)  # [n, T, K, 2]
        >>> points_in_polygon_set(pts, torch.tensor([0]), ps)[0, 0, 0].tolist()
        [True, False, False]
    """

    edge_start: torch.Tensor
    edge_end: torch.Tensor
    bundle_polygon: torch.Tensor
    bundle_box: torch.Tensor
    num_polygons: int

    @classmethod
    def build(
        cls,
        polygon_xy: torch.Tensor,
        num_vertices: torch.Tensor,
        valid: torch.Tensor,
        *,
        edges_per_bundle: int = 8,
    ) -> PolygonSet:
        """From padded rings ``polygon_xy [B, Q, V, 2]``, vertex counts ``[B, Q]`` and validity ``[B, Q]``."""
        B, Q, V, _ = polygon_xy.shape
        E = edges_per_bundle
        idx = torch.arange(V, device=polygon_xy.device)
        nv = num_vertices.clamp(min=1)[..., None]  # [B, Q, 1]
        nxt = torch.where(idx + 1 < nv, idx + 1, torch.zeros_like(idx))  # ring closure
        start = polygon_xy
        end = torch.gather(polygon_xy, 2, nxt[..., None].expand(B, Q, V, 2))
        edge_ok = (idx < nv) & valid[..., None]  # [B, Q, V]
        nb = -(-V // E)  # bundles per polygon
        pad = nb * E - V
        if pad:
            start = torch.cat([start, start[:, :, -1:].expand(B, Q, pad, 2)], 2)
            end = torch.cat([end, end[:, :, -1:].expand(B, Q, pad, 2)], 2)
            edge_ok = torch.cat([edge_ok, edge_ok.new_zeros(B, Q, pad)], 2)
        # invalid edges -> degenerate at a far point, never crossing, never touching a real point
        far = torch.full_like(start, float("inf"))
        start = torch.where(edge_ok[..., None], start, far).reshape(B, Q * nb, E, 2)
        end = torch.where(edge_ok[..., None], end, far).reshape(B, Q * nb, E, 2)
        ok = edge_ok.reshape(B, Q * nb, E)
        big = torch.tensor(float("inf"), dtype=polygon_xy.dtype, device=polygon_xy.device)
        lo = torch.where(ok[..., None], torch.minimum(start, end), big).amin(2)  # [B, U, 2]
        hi = torch.where(ok[..., None], torch.maximum(start, end), -big).amax(2)
        box = torch.cat([lo, hi], -1)  # [B, U, 4]
        bundle_polygon = torch.arange(Q, device=polygon_xy.device).repeat_interleave(nb).expand(B, -1)
        keep = ok.any(-1).any(0)  # drop bundles that are padding in every scene
        return cls(
            start[:, keep].contiguous(),
            end[:, keep].contiguous(),
            bundle_polygon[:, keep].contiguous(),
            box[:, keep].contiguous(),
            Q,
        )


def points_in_polygon_set(
    points: torch.Tensor, scene_index: torch.Tensor, polygons: PolygonSet
) -> torch.Tensor:
    """Strict point-in-polygon for groups of nearby points against every polygon of their scene.

    Points are grouped (e.g. the corners and centre of one box at one time step); bundles of polygon edges
    are first filtered by the groups' bounding boxes, so the exact ray-casting test only runs where a
    crossing is possible.

    Shapes:
        points [n, T, K, 2], scene_index int64 [n] -> inside bool [n, T, Q, K]
    """
    n, T, K, _ = points.shape
    Q = polygons.num_polygons
    device = points.device
    inside_count = torch.zeros(n * T * Q * K, dtype=torch.int32, device=device)
    if n == 0 or polygons.bundle_box.shape[1] == 0 or Q == 0:
        return inside_count.reshape(n, T, Q, K).bool()
    grp_lo, grp_hi = points.amin(2), points.amax(2)  # [n, T, 2]
    row_lo, row_hi = grp_lo.amin(1), grp_hi.amax(1)  # [n, 2]
    bbox = polygons.bundle_box[scene_index]  # [n, U, 4]
    # a +x ray from p can cross a bundle only if p.y is in its y-range and p.x <= its xmax
    cand = (
        (row_lo[:, None, 1] <= bbox[..., 3])
        & (row_hi[:, None, 1] >= bbox[..., 1])
        & (row_lo[:, None, 0] <= bbox[..., 2])
    )  # [n, U]
    r1, u1 = cand.nonzero(as_tuple=True)
    if r1.numel() == 0:
        return inside_count.reshape(n, T, Q, K).bool()
    b1 = bbox[r1, u1]  # [P1, 4]
    glo, ghi = grp_lo[r1], grp_hi[r1]  # [P1, T, 2]
    cand_t = (
        (glo[..., 1] <= b1[:, None, 3]) & (ghi[..., 1] >= b1[:, None, 1]) & (glo[..., 0] <= b1[:, None, 2])
    )
    p2, t2 = cand_t.nonzero(as_tuple=True)
    if p2.numel() == 0:
        return inside_count.reshape(n, T, Q, K).bool()
    rows, bundles = r1[p2], u1[p2]
    scenes = scene_index[rows]
    pts = points[rows, t2]  # [P2, K, 2]
    a = polygons.edge_start[scenes, bundles]  # [P2, E, 2]
    b = polygons.edge_end[scenes, bundles]
    cross, on_edge = _ray_cross_and_boundary(
        pts[:, :, None, 0],
        pts[:, :, None, 1],
        a[:, None, :, 0],
        a[:, None, :, 1],
        b[:, None, :, 0],
        b[:, None, :, 1],
    )  # [P2, K, E]
    value = cross.sum(-1, dtype=torch.int32) + on_edge.any(-1).to(torch.int32) * (1 << 20)  # [P2, K]
    q = polygons.bundle_polygon[scenes, bundles]
    flat = ((rows * T + t2) * Q + q)[:, None] * K + torch.arange(K, device=device)  # [P2, K]
    inside_count.index_add_(0, flat.reshape(-1), value.reshape(-1))
    count = inside_count.reshape(n, T, Q, K)
    return ((count % 2) == 1) & (count < (1 << 20))


def box_intersects_polygon(
    corners: torch.Tensor, edge_start: torch.Tensor, edge_end: torch.Tensor, edge_valid: torch.Tensor
) -> torch.Tensor:
    """Whether convex boxes intersect general polygons (touching counts).

    True when a box edge meets a polygon edge, when a box corner is inside the polygon or when a polygon
    vertex is inside the box.

    Shapes:
        corners [K, 4, 2] (ring order), edge_start / edge_end [K, V, 2], edge_valid bool [K, V] -> bool [K]
    """
    box_a = corners  # [K, 4, 2]
    box_b = corners.roll(-1, dims=1)
    hit = segments_intersect(box_a[:, :, None], box_b[:, :, None], edge_start[:, None], edge_end[:, None])
    hit = (hit & edge_valid[:, None]).flatten(1).any(-1)
    # one box corner inside the polygon (ray casting over valid edges)
    c = corners[:, 0]
    cross, _ = _ray_cross_and_boundary(
        c[:, None, 0],
        c[:, None, 1],
        edge_start[..., 0],
        edge_start[..., 1],
        edge_end[..., 0],
        edge_end[..., 1],
    )
    inside = ((cross & edge_valid).sum(-1) % 2) == 1
    # one polygon vertex inside the box (non-strict; the box ring is convex)
    first = edge_valid.to(torch.int64).argmax(-1)
    v = edge_start[torch.arange(len(first), device=first.device), first]  # [K, 2]
    o = _orient(
        box_a[..., 0], box_a[..., 1], box_b[..., 0], box_b[..., 1], v[:, None, 0], v[:, None, 1]
    )  # [K, 4]
    vin = (o >= 0).all(-1) | (o <= 0).all(-1)
    return hit | inside | (vin & edge_valid.any(-1))


# --------------------------------------------------------------------------------------------------
# polylines
def _segment_projection(points, seg_a, seg_b):
    """Closest-point parameter (clamped) and squared distance from points to segments (broadcast)."""
    d = seg_b - seg_a
    len2 = (d * d).sum(-1)
    w = points - seg_a
    t = torch.where(
        len2 > 0, (w * d).sum(-1) / torch.where(len2 > 0, len2, torch.ones_like(len2)), torch.zeros_like(len2)
    ).clamp(0.0, 1.0)
    diff = w - t[..., None] * d
    return t, (diff * diff).sum(-1)


def polyline_project(points: torch.Tensor, polyline: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Arc length along a polyline to the closest point (shapely ``LineString.project``).

    Ties go to the first closest segment, as GEOS; invalid (padding) vertices must come last.

    Shapes:
        points [..., M, 2], polyline [..., C, 2], valid bool [..., C] -> arc length [..., M]
    """
    a, b = polyline[..., :-1, :], polyline[..., 1:, :]  # [..., S, 2]
    seg_ok = valid[..., :-1] & valid[..., 1:]
    seg_len = torch.where(seg_ok, torch.linalg.vector_norm(b - a, dim=-1), torch.zeros_like(a[..., 0]))
    start = torch.cumsum(seg_len, -1) - seg_len  # [..., S]
    t, dist2 = _segment_projection(
        points[..., :, None, :], a[..., None, :, :], b[..., None, :, :]
    )  # [..., M, S]
    dist = torch.sqrt(dist2)
    dist = torch.where(seg_ok[..., None, :], dist, torch.full_like(dist, float("inf")))
    best = dist.argmin(-1, keepdim=True)  # first minimum
    measure = start[..., None, :] + seg_len[..., None, :] * t
    return torch.gather(measure, -1, best).squeeze(-1)


def polyline_distance_within(
    points: torch.Tensor,
    scene_index: torch.Tensor,
    polyline: torch.Tensor,
    valid: torch.Tensor,
    threshold: float,
    *,
    segments_per_group: int = 16,
) -> torch.Tensor:
    """Whether each point lies within ``threshold`` of its scene's polyline (distance <= threshold).

    Segments are grouped; a group is tested exactly only where its bounding box grown by ``threshold``
    contains the point.

    Shapes:
        points [n, T, 2], scene_index int64 [n], polyline [B, C, 2], valid bool [B, C] -> bool [n, T]
    """
    n, T, _ = points.shape
    B, C, _ = polyline.shape
    out = torch.zeros(n * T, dtype=torch.int32, device=points.device)
    if C < 2 or n == 0:
        return out.reshape(n, T) > 0
    a, b = polyline[:, :-1], polyline[:, 1:]  # [B, S, 2]
    seg_ok = valid[:, :-1] & valid[:, 1:]
    S = a.shape[1]
    W = segments_per_group
    ng = -(-S // W)
    pad = ng * W - S
    if pad:
        a = torch.cat([a, a[:, -1:].expand(B, pad, 2)], 1)
        b = torch.cat([b, b[:, -1:].expand(B, pad, 2)], 1)
        seg_ok = torch.cat([seg_ok, seg_ok.new_zeros(B, pad)], 1)
    a, b, seg_ok = a.reshape(B, ng, W, 2), b.reshape(B, ng, W, 2), seg_ok.reshape(B, ng, W)
    inf = torch.tensor(float("inf"), dtype=polyline.dtype, device=polyline.device)
    lo = torch.where(seg_ok[..., None], torch.minimum(a, b), inf).amin(2) - threshold  # [B, ng, 2]
    hi = torch.where(seg_ok[..., None], torch.maximum(a, b), -inf).amax(2) + threshold
    flat_pts = points.reshape(n * T, 2)
    flat_scene = scene_index.repeat_interleave(T)
    glo, ghi = lo[flat_scene], hi[flat_scene]  # [nT, ng, 2]
    cand = ((flat_pts[:, None] >= glo) & (flat_pts[:, None] <= ghi)).all(-1)  # [nT, ng]
    pi, gi = cand.nonzero(as_tuple=True)
    if pi.numel() == 0:
        return out.reshape(n, T) > 0
    sc = flat_scene[pi]
    _, dist2 = _segment_projection(flat_pts[pi][:, None], a[sc, gi], b[sc, gi])  # [P, W]
    near = ((torch.sqrt(dist2) <= threshold) & seg_ok[sc, gi]).any(-1)
    out.index_add_(0, pi, near.to(torch.int32))
    return out.reshape(n, T) > 0

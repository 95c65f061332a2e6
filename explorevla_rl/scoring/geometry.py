"""Batched planar geometry for the PDM scorer (pure torch, float64, any device).

Boxes are oriented rectangles given by centre, heading and half extents ("OBB"); intersection tests are
the separating-axis test with non-strict inequalities (touching counts, as shapely's ``intersects``).
Polygons are padded rings ``[..., V, 2]`` (padding repeats the last vertex, which adds zero-length edges).
Point-in-polygon over the map's polygons lives in `area_polygons`.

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

# the ego's dimensions live in the schema (scenes below the scorer draw the ego too); polyline queries live in
# their own module; both re-exported for callers of `geometry`
from explorevla_rl.schema import (
    EGO_FRONT_LENGTH_M,
    EGO_HALF_LENGTH_M,
    EGO_HALF_WIDTH_M,
    EGO_REAR_AXLE_TO_CENTER_M,
    EGO_REAR_LENGTH_M,
    EGO_WHEEL_BASE_M,
    EGO_WIDTH_M,
)
from explorevla_rl.scoring.polyline import polyline_distance_within, polyline_project
from explorevla_rl.scoring.spatial_index import ray_cross_and_boundary

__all__ = [
    "EGO_FRONT_LENGTH_M",
    "EGO_HALF_LENGTH_M",
    "EGO_HALF_WIDTH_M",
    "EGO_REAR_AXLE_TO_CENTER_M",
    "EGO_REAR_LENGTH_M",
    "EGO_WHEEL_BASE_M",
    "EGO_WIDTH_M",
    "OBB",
    "box_intersects_polygon",
    "ego_footprint",
    "ego_obb",
    "obb_intersects",
    "polyline_distance_within",
    "polyline_project",
    "segments_intersect",
]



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
    # a box edge can only meet polygon edges whose bounding box overlaps the box's (same comparisons as the
    # overlap test of `segments_intersect`), so only those pairs are tested
    blo, bhi = corners.amin(1)[:, None], corners.amax(1)[:, None]  # [K, 1, 2]
    elo, ehi = torch.minimum(edge_start, edge_end), torch.maximum(edge_start, edge_end)  # [K, V, 2]
    near = edge_valid & ((elo <= bhi) & (blo <= ehi)).all(-1)  # [K, V]
    k, v = near.nonzero(as_tuple=True)
    pair_hit = segments_intersect(box_a[k], box_b[k], edge_start[k, v][:, None], edge_end[k, v][:, None]).any(
        -1
    )  # [P]
    hit = torch.zeros(len(corners), dtype=torch.int32, device=corners.device)
    hit = hit.index_add_(0, k, pair_hit.to(torch.int32)) > 0
    # one box corner inside the polygon (ray casting over valid edges)
    c = corners[:, 0]
    cross, _ = ray_cross_and_boundary(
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

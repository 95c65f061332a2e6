"""Batched polyline queries for the PDM scorer (pure torch, float64): projection (arc length) and distance.

Segments are grouped with their bounding boxes, so the exact segment tests only run near each point.

Example:
    >>> import torch
    >>> from explorevla_rl.scoring.polyline import polyline_project
    >>> line = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]], dtype=torch.float64)  # [B, C, 2]
    >>> pts = torch.tensor([[[4.0, 1.0], [11.0, 5.0]]], dtype=torch.float64)  # [n, M, 2]
    >>> polyline_project(pts, torch.tensor([0]), line, torch.ones(1, 3, dtype=torch.bool)).tolist()
    [[4.0, 15.0]]
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["PolylineIndex", "polyline_distance_within", "polyline_project"]


def _segment_groups(polyline: torch.Tensor, valid: torch.Tensor, width: int):
    """Split each polyline into groups of ``width`` segments with their bounding boxes.

    Shapes:
        polyline [B, C, 2], valid [B, C] -> a, b [B, ng, W, 2], ok [B, ng, W], lo, hi [B, ng, 2],
        index [B, ng, W]
    """
    B = polyline.shape[0]
    a, b = polyline[:, :-1], polyline[:, 1:]  # [B, S, 2]
    ok = valid[:, :-1] & valid[:, 1:]
    S = a.shape[1]
    ng = -(-S // width)
    pad = ng * width - S
    index = torch.arange(ng * width, device=polyline.device).expand(B, -1)
    if pad:
        a = torch.cat([a, a[:, -1:].expand(B, pad, 2)], 1)
        b = torch.cat([b, b[:, -1:].expand(B, pad, 2)], 1)
        ok = torch.cat([ok, ok.new_zeros(B, pad)], 1)
    a, b, ok = a.reshape(B, ng, width, 2), b.reshape(B, ng, width, 2), ok.reshape(B, ng, width)
    inf = torch.tensor(float("inf"), dtype=polyline.dtype, device=polyline.device)
    lo = torch.where(ok[..., None], torch.minimum(a, b), inf).amin(2)  # [B, ng, 2]
    hi = torch.where(ok[..., None], torch.maximum(a, b), -inf).amax(2)
    return a, b, ok, lo, hi, index.reshape(B, ng, width)


def _segment_fields(a: torch.Tensor, b: torch.Tensor, ok: torch.Tensor, index: torch.Tensor) -> dict:
    """Per-field contiguous rows ``[B * ng, W]`` of grouped segments: start, direction, squared length
    (1 for zero-length segments, whose direction is 0: their closest point is the start either way)."""
    d = b - a
    dx, dy = d[..., 0], d[..., 1]
    len2 = dx * dx + dy * dy
    len2 = torch.where(len2 > 0, len2, torch.ones_like(len2))
    fields = {"ax": a[..., 0], "ay": a[..., 1], "dx": dx, "dy": dy, "len2": len2, "ok": ok}
    fields["index"] = index
    return {k: v.flatten(0, 1).contiguous() for k, v in fields.items()}


@dataclass
class PolylineIndex:
    """The per-scene part of the polyline queries, computed once: segment groups of ``width`` segments with
    their boxes and contiguous fields, and each segment's length and start arc length.

    Shapes:
        lo, hi [B, ng, 2]; fields: rows [B * ng, W] (see `_segment_fields`); seg_len, seg_start [B, S]

    Example:
        >>> import torch
        >>> line = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]], dtype=torch.float64)
        >>> index = PolylineIndex.build(line, torch.ones(1, 3, dtype=torch.bool), 8)
        >>> pts = torch.tensor([[[4.0, 1.0], [11.0, 5.0]]], dtype=torch.float64)
        >>> polyline_project(pts, torch.tensor([0]), line, None, index=index).tolist()
        [[4.0, 15.0]]
    """

    width: int
    lo: torch.Tensor
    hi: torch.Tensor
    fields: dict
    seg_len: torch.Tensor
    seg_start: torch.Tensor

    @classmethod
    def build(cls, polyline: torch.Tensor, valid: torch.Tensor, width: int) -> PolylineIndex:
        """From polylines ``[B, C, 2]`` (C >= 2) and their vertex validity ``[B, C]``."""
        seg_len = torch.where(
            valid[:, :-1] & valid[:, 1:],
            torch.linalg.vector_norm(polyline[:, 1:] - polyline[:, :-1], dim=-1),
            polyline.new_zeros(()),
        )  # [B, S]
        a, b, ok, lo, hi, seg_index = _segment_groups(polyline, valid, width)
        return cls(
            width=width,
            lo=lo,
            hi=hi,
            fields=_segment_fields(a, b, ok, seg_index),
            seg_len=seg_len,
            seg_start=torch.cumsum(seg_len, -1) - seg_len,
        )

    @property
    def num_groups(self) -> int:
        return int(self.lo.shape[1])


def _project_rows(px: torch.Tensor, py: torch.Tensor, f: dict, sg: torch.Tensor):
    """Closest-point parameter (clamped) and squared distance of points ``px, py [P, 1]`` to the segment
    rows ``sg [P]`` of fields ``f`` (per-axis operands ``[P, W]``; two-term sums written out)."""
    ax, ay, dx, dy, len2 = (torch.index_select(f[k], 0, sg) for k in ("ax", "ay", "dx", "dy", "len2"))
    wx, wy = px - ax, py - ay
    t = (wx * dx + wy * dy).div_(len2).clamp_(0.0, 1.0)  # 0 on zero-length segments
    ex, ey = wx - t * dx, wy - t * dy
    return t, ex * ex + ey * ey


def polyline_project(
    points: torch.Tensor,
    scene_index: torch.Tensor,
    polyline: torch.Tensor,
    valid: torch.Tensor | None,
    *,
    segments_per_group: int = 8,
    index: PolylineIndex | None = None,
) -> torch.Tensor:
    """Arc length along each scene's polyline to the closest point (shapely ``LineString.project``).

    Ties go to the first closest segment, as GEOS; invalid (padding) vertices must come last. Segment groups
    whose bounding box is farther than the best upper bound are skipped; the result is exact. ``index``
    (`PolylineIndex.build` of the same polylines) saves the per-scene work; ``valid`` is then unused.

    Shapes:
        points [n, M, 2], scene_index int64 [n], polyline [B, C, 2], valid bool [B, C] -> arc length [n, M]
    """
    n, Mp, _ = points.shape
    if polyline.shape[1] < 2:
        raise ValueError(
            "polyline_project needs polylines of at least 2 points, got polyline of shape "
            f"{tuple(polyline.shape)} [B, C, 2]; a scene without a route centerline has no progress "
            "(convert it with a map)"
        )
    if index is None:
        index = PolylineIndex.build(polyline, valid, segments_per_group)
    lo, hi, f, ng = index.lo, index.hi, index.fields, index.num_groups
    S = index.seg_len.shape[1]
    flat = points.reshape(n * Mp, 2)
    sc = scene_index.repeat_interleave(Mp)
    # bounds per point and group, per axis on contiguous [nM, ng] operands: the distance to the group's box
    # (lower) and to its farthest corner (upper), squared; invalid groups are at infinity
    gap2, far2 = None, None
    for axis in (0, 1):
        p = flat[:, axis, None]  # [nM, 1]
        below = torch.index_select(lo[..., axis].contiguous(), 0, sc) - p  # [nM, ng]
        above = p - torch.index_select(hi[..., axis].contiguous(), 0, sc)
        gap = torch.maximum(below, above).clamp(min=0)
        far = torch.maximum(below.abs(), above.abs())
        gap2 = gap * gap if gap2 is None else gap2.addcmul_(gap, gap)
        far2 = far * far if far2 is None else far2.addcmul_(far, far)
    best = far2.amin(-1, keepdim=True)  # every point is within sqrt(best) of some segment
    pi, gi = (gap2 <= best * (1 + 1e-9)).nonzero(as_tuple=True)  # slack: conservative under rounding
    sg = sc[pi] * ng + gi  # (scene, group) row of each pair

    pts = torch.index_select(flat, 0, pi)  # [P, 2]
    t, d2 = _project_rows(pts[:, 0, None], pts[:, 1, None], f, sg)  # [P, W]
    dist = torch.where(torch.index_select(f["ok"], 0, sg), torch.sqrt(d2), torch.full_like(d2, float("inf")))
    idx = torch.index_select(f["index"], 0, sg)  # [P, W]
    dist_f, idx_f, t_f, pi_f = (
        dist.reshape(-1),
        idx.reshape(-1),
        t.reshape(-1),
        pi.repeat_interleave(index.width),
    )
    dmin = torch.full((n * Mp,), float("inf"), dtype=points.dtype, device=points.device)
    dmin = dmin.scatter_reduce(0, pi_f, dist_f, reduce="amin")
    is_min = dist_f == dmin[pi_f]
    first = torch.full((n * Mp,), S, dtype=torch.int64, device=points.device).scatter_reduce(
        0, pi_f[is_min], idx_f[is_min], reduce="amin"
    )  # first closest segment
    pick = is_min & (idx_f == first[pi_f])
    t_best = torch.zeros(n * Mp, dtype=points.dtype, device=points.device)
    t_best[pi_f[pick]] = t_f[pick]
    seg = first.clamp(max=S - 1)
    measure = index.seg_start[sc, seg] + index.seg_len[sc, seg] * t_best
    return measure.reshape(n, Mp)


def polyline_distance_within(
    points: torch.Tensor,
    scene_index: torch.Tensor,
    polyline: torch.Tensor,
    valid: torch.Tensor,
    threshold: float,
    *,
    segments_per_group: int = 4,
    index: PolylineIndex | None = None,
) -> torch.Tensor:
    """Whether each point lies within ``threshold`` of its scene's polyline (distance <= threshold).

    Segments are grouped; a group is tested exactly only where its bounding box grown by ``threshold``
    contains the point. ``index`` (`PolylineIndex.build` of the same polylines) saves the per-scene work.

    Shapes:
        points [n, T, 2], scene_index int64 [n], polyline [B, C, 2], valid bool [B, C] -> bool [n, T]
    """
    n, T, _ = points.shape
    out = torch.zeros(n * T, dtype=torch.int32, device=points.device)
    if polyline.shape[1] < 2 or n == 0:
        return out.reshape(n, T) > 0
    if index is None:
        index = PolylineIndex.build(polyline, valid, segments_per_group)
    lo, hi = index.lo - threshold, index.hi + threshold
    row_lo, row_hi = points.amin(1), points.amax(1)  # [n, 2]
    cand = None
    for axis in (0, 1):  # per axis on contiguous [n, ng] operands
        glo = torch.index_select(lo[..., axis].contiguous(), 0, scene_index)  # [n, ng]
        ghi = torch.index_select(hi[..., axis].contiguous(), 0, scene_index)
        c = (row_hi[:, axis, None] >= glo) & (row_lo[:, axis, None] <= ghi)
        cand = c if cand is None else cand & c
    r, g = cand.nonzero(as_tuple=True)
    if r.numel() == 0:
        return out.reshape(n, T) > 0
    px, py = (torch.index_select(points[..., i].contiguous(), 0, r) for i in (0, 1))  # [P, T]
    ng = lo.shape[1]
    rows = torch.index_select(scene_index, 0, r) * ng + g  # (scene, group) row of each pair
    blo, bhi = (torch.index_select(x.reshape(-1, 2), 0, rows) for x in (lo, hi))  # [P, 2]
    inbox = (
        (px >= blo[:, 0, None]) & (py >= blo[:, 1, None]) & (px <= bhi[:, 0, None]) & (py <= bhi[:, 1, None])
    )  # [P, T]
    k, t = inbox.nonzero(as_tuple=True)
    rr, gg = r[k], g[k]
    sg = scene_index[rr] * ng + gg  # (scene, group) row of each pair
    f = index.fields
    pt = rr * T + t
    px1, py1 = (torch.index_select(points[..., i].reshape(n * T), 0, pt)[:, None] for i in (0, 1))  # [P2, 1]
    _, dist2 = _project_rows(px1, py1, f, sg)  # [P2, W]
    near = ((torch.sqrt(dist2) <= threshold) & torch.index_select(f["ok"], 0, sg)).any(-1)
    out.index_add_(0, pt, near.to(torch.int32))
    return out.reshape(n, T) > 0

"""Horizontal strips of polygon edges: the exact ray-casting test only reads the edges near a point.

A +x ray from a point ``(px, py)`` can only cross, or find the point on, an edge whose y-range contains
``py``. Each polygon's y-range is cut into equal strips (a few per edge) and every edge is listed in each
strip its y-range overlaps, widened by a margin far above rounding error, so that the strip a point
falls in always lists every edge that can matter to it. The test over a strip's edges is therefore the
same exact test as over all edges of the polygon (edges that cannot matter add nothing).

Example:
    >>> import torch
    >>> from explorevla_rl.scoring.spatial_index import EdgeStrips, points_in_strips
    >>> start = torch.tensor([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]], dtype=torch.float64)
    >>> strips = EdgeStrips.build(start, start.roll(-1, 0), torch.zeros(4, dtype=torch.int64), 1)
    >>> px = torch.tensor([[1.0, 2.0, 3.0, 1.0]], dtype=torch.float64)
    >>> py = torch.tensor([[1.0, 1.0, 1.0, 2.0]], dtype=torch.float64)
    >>> points_in_strips(strips, torch.tensor([0]), px, py).tolist()  # strict: the boundary is outside
    [[True, False, False, False]]
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["EdgeStrips", "points_in_strips", "ray_cross_and_boundary"]

# widening of an edge's strip range, in strip heights (rounding error of the strip index is ~1e-13)
_MARGIN = 1e-6


def ray_cross_and_boundary(px, py, ax, ay, bx, by, dx=None, dy=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Crossings of the +x ray from p with edge a-b and whether p lies on the edge (broadcast tensors).

    The crossing rule is PNPOLY's (the edge straddles p's y, half-open), with the side of p decided by the
    sign of the orientation of (a, b, p) instead of a division. Edges at infinity never count. ``dx, dy``
    (``b - a``, computed by the caller once per edge) may be passed to save the subtractions.
    """
    if dx is None or dy is None:
        dx, dy = bx - ax, by - ay
    orient = dx * (py - ay) - dy * (px - ax)
    straddle = (ay > py) != (by > py)
    cross = straddle & torch.where(dy > 0, orient > 0, orient < 0)
    on_line = orient == 0
    if not bool(on_line.any()):
        return cross, on_line
    on_edge = (
        on_line
        & (px >= torch.minimum(ax, bx))
        & (px <= torch.maximum(ax, bx))
        & (py >= torch.minimum(ay, by))
        & (py <= torch.maximum(ay, by))
    )
    return cross, on_edge


@dataclass
class EdgeStrips:
    """Edges of ``R`` polygons binned into horizontal strips, stored compressed (CSR).

    Shapes:
        num_strips, strip_first int64 [R]; y0, height [R] (strip ``k`` of polygon ``r`` covers
        ``y0 + [k, k + 1] * height`` and is row ``strip_first[r] + k``); chunk_first, chunk_count int64
        [sum(num_strips)] (the strip's edges fill chunks ``chunk_first + [0, chunk_count)`` of ``W`` edges);
        chunks [6, Y, W] (ax, ay, bx, by, bx - ax, by - ay; padding edges at infinity)

    Example:
        >>> import torch
        >>> a, b = torch.zeros(1, 2, dtype=torch.float64), torch.ones(1, 2, dtype=torch.float64)
        >>> EdgeStrips.build(a, b, torch.zeros(1, dtype=torch.int64), 1, strips_per_edge=2.0).chunk_count
        tensor([1, 1])
    """

    num_strips: torch.Tensor
    strip_first: torch.Tensor
    y0: torch.Tensor
    height: torch.Tensor
    chunk_first: torch.Tensor
    chunk_count: torch.Tensor
    chunks: torch.Tensor

    @classmethod
    def build(
        cls,
        start: torch.Tensor,
        end: torch.Tensor,
        polygon: torch.Tensor,
        num_polygons: int,
        *,
        strips_per_edge: float = 2.0,
        chunk_edges: int = 4,
    ) -> EdgeStrips:
        """From edges ``start, end [Ne, 2]`` of polygons ``polygon int64 [Ne]`` in ``[0, num_polygons)``.

        A polygon with ``m`` edges gets ``ceil(strips_per_edge * m)`` strips.
        """
        R = num_polygons
        device, dtype = start.device, start.dtype
        edges = torch.bincount(polygon, minlength=R)
        S = torch.ceil(edges.to(dtype) * strips_per_edge).to(torch.int64).clamp(min=1)  # [R]
        strip_first = torch.cumsum(S, 0) - S
        ylo = torch.minimum(start[:, 1], end[:, 1])  # [Ne]
        yhi = torch.maximum(start[:, 1], end[:, 1])
        y0 = torch.full((R,), float("inf"), dtype=dtype, device=device).scatter_reduce(
            0, polygon, ylo, "amin", include_self=True
        )
        y1 = torch.full((R,), -float("inf"), dtype=dtype, device=device).scatter_reduce(
            0, polygon, yhi, "amax", include_self=True
        )
        height = (y1 - y0) / S
        height = torch.where(torch.isfinite(height) & (height > 0), height, torch.ones_like(height))
        y0 = torch.where(torch.isfinite(y0), y0, torch.zeros_like(y0))
        last = S[polygon] - 1  # last strip of each edge's polygon
        k_lo = torch.floor((ylo - y0[polygon]) / height[polygon] - _MARGIN).to(torch.int64).clamp(min=0)
        k_hi = torch.floor((yhi - y0[polygon]) / height[polygon] + _MARGIN).to(torch.int64)
        k_hi = torch.minimum(k_hi, last)
        k_lo = torch.minimum(k_lo, k_hi)
        count = k_hi - k_lo + 1  # strips per edge
        edge = torch.repeat_interleave(torch.arange(start.shape[0], device=device), count)  # [X]
        rank = torch.arange(edge.numel(), device=device) - (torch.cumsum(count, 0) - count)[edge]
        strip = strip_first[polygon[edge]] + k_lo[edge] + rank  # [X]
        strip, order = torch.sort(strip, stable=True)
        edge = edge[order]
        W = chunk_edges
        edge_count = torch.bincount(strip, minlength=int(S.sum()))  # [sum(S)]
        chunk_count = torch.div(edge_count + W - 1, W, rounding_mode="floor")
        chunk_first = torch.cumsum(chunk_count, 0) - chunk_count
        slot = torch.arange(strip.numel(), device=device) - (torch.cumsum(edge_count, 0) - edge_count)[strip]
        fields = torch.cat([start[edge], end[edge], end[edge] - start[edge]], -1).T  # [6, X]
        chunks = torch.full((6, int(chunk_count.sum()), W), float("inf"), dtype=dtype, device=device)
        chunks[:, chunk_first[strip] + torch.div(slot, W, rounding_mode="floor"), slot % W] = fields
        return cls(
            num_strips=S,
            strip_first=strip_first,
            y0=y0,
            height=height,
            chunk_first=chunk_first,
            chunk_count=chunk_count,
            chunks=chunks,
        )


def points_in_strips(
    strips: EdgeStrips, polygon: torch.Tensor, px: torch.Tensor, py: torch.Tensor
) -> torch.Tensor:
    """Strict point-in-polygon by ray casting over the edges of each point's strip.

    Points outside a polygon's y-range fall in its first or last strip, whose edges cannot reach them.

    Shapes:
        polygon int64 [n] (index into the strips' polygons), px, py [n, K] -> inside bool [n, K]
    """
    n, K = px.shape
    u = (py - strips.y0[polygon, None]) / strips.height[polygon, None]  # [n, K]
    last = (strips.num_strips[polygon, None] - 1).to(u.dtype)  # [n, 1]
    k = torch.minimum(torch.nan_to_num(torch.floor(u), nan=0.0).clamp(min=0), last).to(torch.int64)
    sid = (strips.strip_first[polygon, None] + k).flatten()  # [n * K]
    count = strips.chunk_count[sid]
    point = torch.repeat_interleave(torch.arange(n * K, device=px.device), count)  # [Y]
    first = torch.cumsum(count, 0) - count
    chunk = strips.chunk_first[sid][point] + torch.arange(point.numel(), device=px.device) - first[point]
    ax, ay, bx, by, dx, dy = (torch.index_select(f, 0, chunk) for f in strips.chunks)  # 6 x [Y, W]
    cross, on_edge = ray_cross_and_boundary(
        torch.index_select(px.flatten(), 0, point)[:, None],
        torch.index_select(py.flatten(), 0, point)[:, None],
        ax,
        ay,
        bx,
        by,
        dx,
        dy,
    )  # [Y, W]
    value = cross.sum(-1, dtype=torch.int32) + on_edge.any(-1).to(torch.int32) * (1 << 20)  # [Y]
    crossings = torch.zeros(n * K, dtype=torch.int32, device=px.device).index_add_(0, point, value)
    return (((crossings % 2) == 1) & (crossings < (1 << 20))).reshape(n, K)

"""Horizontal strips of polygon edges: the exact ray-casting test only reads the edges near a point.

A +x ray from a point ``(px, py)`` can only cross, or find the point on, an edge whose y-range contains
``py``. Each polygon's y-range is cut into equal strips (a few per edge) and every edge is listed in each
strip its y-range overlaps, widened by a margin far above rounding error, so that the strip a point
falls in always lists every edge that can matter to it. The test over a strip's edges is therefore the
same exact test as over all edges of the polygon (edges that cannot matter add nothing).

Most points need no ray at all: within a strip, an x-interval that no listed edge reaches (a free gap) is
wholly inside or wholly outside the polygon. Each strip keeps its hull (left of it and right of it is
outside) and its widest inside gap, both from the edges' x-ranges over the strip widened by a rounding
allowance; only points in neither go through the ray-casting test.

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
        chunks [6, Y, W] (ax, ay, bx, by, bx - ax, by - ay; padding edges at infinity);
        y_top [R] (highest vertex); hull [2, sum(num_strips)] (no edge of the strip left / right of it),
        gap [2, sum(num_strips)] (the widest inside free gap, open interval; empty when none)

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
    y_top: torch.Tensor
    hull: torch.Tensor
    gap: torch.Tensor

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
        hull, gap = _free_gaps(start, end, edge, strip, slot, edge_count, polygon, strip_first, y0, height)
        return cls(
            num_strips=S,
            strip_first=strip_first,
            y0=y0,
            height=height,
            chunk_first=chunk_first,
            chunk_count=chunk_count,
            chunks=chunks,
            y_top=y1,
            hull=hull,
            gap=gap,
        )


# most edges of one strip that the free-gap summary reads (strips with more are always ray cast)
_GAP_EDGES = 16
# half the listing margin: the slab over which edges' x-ranges are taken (covers every point of a strip)
_CLIP = _MARGIN / 2
# rounding allowance of the x-ranges, relative to the coordinate scale
_GAP_REL = 1e-9


def _free_gaps(start, end, edge, strip, slot, edge_count, polygon, strip_first, y0, height):
    """Hull ``[2, S]`` and widest inside free gap ``[2, S]`` of every strip (see the module docstring).

    ``edge``, ``strip``, ``slot`` ``[X]`` list every (strip, edge) pair with the edge's rank in its strip.
    """
    S = edge_count.numel()
    dtype, device = start.dtype, start.device
    inf = float("inf")
    r = polygon[edge]  # [X]
    k = (strip - strip_first[r]).to(dtype)
    h = height[r]
    lo_y, hi_y = y0[r] + (k - _CLIP) * h, y0[r] + (k + 1 + _CLIP) * h  # the strip's slab
    a, b = start[edge], end[edge]  # [X, 2]
    ya = torch.maximum(torch.minimum(a[:, 1], b[:, 1]), lo_y)
    yb = torch.minimum(torch.maximum(a[:, 1], b[:, 1]), hi_y)
    yb = torch.maximum(ya, yb)
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    flat = dy == 0
    slope = dx / torch.where(flat, torch.ones_like(dy), dy)
    xa, xb = a[:, 0] + (ya - a[:, 1]) * slope, a[:, 0] + (yb - a[:, 1]) * slope
    x_lo = torch.where(flat, torch.minimum(a[:, 0], b[:, 0]), torch.minimum(xa, xb))
    x_hi = torch.where(flat, torch.maximum(a[:, 0], b[:, 0]), torch.maximum(xa, xb))
    scale = 1.0 + (start.abs().amax() if start.numel() else start.new_zeros(()))
    allowance = _GAP_REL * scale
    x_lo, x_hi = x_lo - allowance, x_hi + allowance
    ymid = y0[r] + (k + 0.5) * h
    straddle = ((a[:, 1] > ymid) != (b[:, 1] > ymid)).to(torch.int64)
    # dense [S, W] per strip, sorted by the left end of the x-ranges
    W = max(1, min(_GAP_EDGES, int(edge_count.max()) if S else 1))
    keep = slot < W
    lo_d = torch.full((S, W), inf, dtype=dtype, device=device)
    hi_d = torch.full((S, W), -inf, dtype=dtype, device=device)
    st_d = torch.zeros(S, W, dtype=torch.int64, device=device)
    lo_d[strip[keep], slot[keep]] = x_lo[keep]
    hi_d[strip[keep], slot[keep]] = x_hi[keep]
    st_d[strip[keep], slot[keep]] = straddle[keep]
    lo_d, order = torch.sort(lo_d, 1)
    hi_d, st_d = torch.gather(hi_d, 1, order), torch.gather(st_d, 1, order)
    reach = torch.cummax(hi_d, 1).values  # [S, W] right end of the first j + 1 ranges
    # parity of the straddling edges right of gap j (between range j and j + 1): inside when odd
    right = torch.flip(torch.cumsum(torch.flip(st_d, [1]), 1), [1])  # [S, W] sum over ranges >= j
    g_lo, g_hi = reach[:, :-1], lo_d[:, 1:]  # [S, W - 1]
    inside = ((right[:, 1:] % 2) == 1) & (g_hi > g_lo) & torch.isfinite(g_hi)
    width = torch.where(inside, g_hi - g_lo, torch.full_like(g_lo, -inf))
    if W > 1:
        best = width.argmax(1, keepdim=True)
        has = torch.gather(inside, 1, best)[:, 0]
        gap_lo = torch.where(has, torch.gather(g_lo, 1, best)[:, 0], torch.full_like(reach[:, 0], inf))
        gap_hi = torch.where(has, torch.gather(g_hi, 1, best)[:, 0], torch.full_like(reach[:, 0], -inf))
    else:
        gap_lo = torch.full((S,), inf, dtype=dtype, device=device)
        gap_hi = torch.full((S,), -inf, dtype=dtype, device=device)
    hull_lo, hull_hi = lo_d[:, 0], reach[:, -1]
    # strips with more edges than the summary reads, or with none, decide nothing
    full = edge_count <= W
    hull_lo = torch.where(full, hull_lo, torch.full_like(hull_lo, -inf))
    hull_hi = torch.where(full, hull_hi, torch.full_like(hull_hi, inf))
    gap_lo = torch.where(full, gap_lo, torch.full_like(gap_lo, inf))
    gap_hi = torch.where(full, gap_hi, torch.full_like(gap_hi, -inf))
    return torch.stack([hull_lo, hull_hi]), torch.stack([gap_lo, gap_hi])


def points_in_strips(
    strips: EdgeStrips, polygon: torch.Tensor, px: torch.Tensor, py: torch.Tensor
) -> torch.Tensor:
    """Strict point-in-polygon: free gaps decide most points, the others are ray cast over their strip.

    Points outside a polygon's y-range are outside; the others fall in a strip whose slab holds them.

    Shapes:
        polygon int64 [n] (index into the strips' polygons), px, py [n, K] -> inside bool [n, K]
    """
    n, K = px.shape
    u = (py - strips.y0[polygon, None]) / strips.height[polygon, None]  # [n, K]
    last = (strips.num_strips[polygon, None] - 1).to(u.dtype)  # [n, 1]
    k = torch.minimum(torch.nan_to_num(torch.floor(u), nan=0.0).clamp(min=0), last).to(torch.int64)
    sid = (strips.strip_first[polygon, None] + k).flatten()  # [n * K]
    fx, fy = px.flatten(), py.flatten()
    y_out = (fy < strips.y0[polygon, None].expand(n, K).flatten()) | (
        fy > strips.y_top[polygon, None].expand(n, K).flatten()
    )
    hull_lo, hull_hi, gap_lo, gap_hi = (torch.index_select(x, 0, sid) for x in (*strips.hull, *strips.gap))
    in_gap = (fx > gap_lo) & (fx < gap_hi)
    decided = y_out | in_gap | (fx < hull_lo) | (fx > hull_hi)
    inside = in_gap & ~y_out  # [n * K]
    rest = (~decided).nonzero().flatten()  # [N'] points ray cast
    if rest.numel():
        inside[rest] = _ray_cast(
            strips,
            torch.index_select(sid, 0, rest),
            torch.index_select(fx, 0, rest),
            torch.index_select(fy, 0, rest),
        )
    return inside.reshape(n, K)


def _ray_cast(strips: EdgeStrips, sid: torch.Tensor, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """Strict ray-casting test of points ``[N]`` over the edges of their strips ``sid [N]`` -> bool [N]."""
    N = px.shape[0]
    count = strips.chunk_count[sid]
    point = torch.repeat_interleave(torch.arange(N, device=px.device), count)  # [Y]
    first = torch.cumsum(count, 0) - count
    chunk = strips.chunk_first[sid][point] + torch.arange(point.numel(), device=px.device) - first[point]
    ax, ay, bx, by, dx, dy = (torch.index_select(f, 0, chunk) for f in strips.chunks)  # 6 x [Y, W]
    cross, on_edge = ray_cross_and_boundary(
        torch.index_select(px, 0, point)[:, None],
        torch.index_select(py, 0, point)[:, None],
        ax,
        ay,
        bx,
        by,
        dx,
        dy,
    )  # [Y, W]
    value = cross.sum(-1, dtype=torch.int32) + on_edge.any(-1).to(torch.int32) * (1 << 20)  # [Y]
    crossings = torch.zeros(N, dtype=torch.int32, device=px.device).index_add_(0, point, value)
    return ((crossings % 2) == 1) & (crossings < (1 << 20))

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

import dataclasses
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
        gap [2, sum(num_strips)] (the widest inside free gap, open interval; empty when none); hull and
        gap are None when built with ``summarise=False``: `summarised` then computes those of the strips
        a query needs; scale: the coordinate scale of the rounding allowance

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
    hull: torch.Tensor | None
    gap: torch.Tensor | None
    scale: torch.Tensor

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
        summarise: bool = True,
    ) -> EdgeStrips:
        """From edges ``start, end [Ne, 2]`` of polygons ``polygon int64 [Ne]`` in ``[0, num_polygons)``.

        A polygon with ``m`` edges gets ``ceil(strips_per_edge * m)`` strips. ``summarise=False`` leaves
        the hull and free-gap summaries to the queries (`summarised`): cheaper when few strips are used.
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
        total = int(S.sum())
        if total < 2**31:  # int32 keys sort faster (benchmarks/results/design_notes.md)
            strip, order = torch.sort(strip.to(torch.int32), stable=True)
            strip = strip.to(torch.int64)
        else:
            strip, order = torch.sort(strip, stable=True)
        edge = edge[order]
        W = chunk_edges
        edge_count = torch.bincount(strip, minlength=total)  # [sum(S)]
        chunk_count = torch.div(edge_count + W - 1, W, rounding_mode="floor")
        chunk_first = torch.cumsum(chunk_count, 0) - chunk_count
        slot = torch.arange(strip.numel(), device=device) - (torch.cumsum(edge_count, 0) - edge_count)[strip]
        a, b = torch.index_select(start, 0, edge), torch.index_select(end, 0, edge)  # [X, 2]
        fields = torch.cat([a, b, b - a], -1).T  # [6, X]
        chunks = torch.full((6, int(chunk_count.sum()) * W), float("inf"), dtype=dtype, device=device)
        # the slot-th edge of a strip fills chunk chunk_first + slot // W, column slot % W
        chunks.index_copy_(1, torch.index_select(chunk_first, 0, strip) * W + slot, fields)
        chunks = chunks.reshape(6, -1, W)
        scale = (start.abs().sum(-1).amax() if start.numel() else start.new_zeros(())) + (
            end.abs().sum(-1).amax() if end.numel() else 0.0
        )
        hull, gap = (
            _free_gaps(chunks, chunk_first, chunk_count, S, y0, height, scale) if summarise else (None, None)
        )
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
            scale=torch.as_tensor(scale, dtype=dtype, device=device),
        )

    def strip_of(self, polygon: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
        """The strip (row) each point's y falls in, clamped to its polygon's strips.

        Shapes:
            polygon int64 [n], py [n, K] -> int64 [n * K]
        """
        u = (py - self.y0[polygon, None]) / self.height[polygon, None]  # [n, K]
        last = (self.num_strips[polygon, None] - 1).to(u.dtype)  # [n, 1]
        k = torch.minimum(torch.nan_to_num(torch.floor(u), nan=0.0).clamp(min=0), last).to(torch.int64)
        return (self.strip_first[polygon, None] + k).flatten()

    def summarised(self, strip: torch.Tensor) -> EdgeStrips:
        """These strips with the summaries of (at least) the strips ``strip int64 [M]`` (itself when they
        are all there); strips left out get none (every point of theirs is ray cast)."""
        if self.hull is not None:
            return self
        total = self.chunk_count.numel()
        need = torch.zeros(total, dtype=torch.bool, device=strip.device)
        need[strip] = True
        hull, gap = _free_gaps(
            self.chunks,
            self.chunk_first,
            self.chunk_count,
            self.num_strips,
            self.y0,
            self.height,
            self.scale,
            need=need,
        )
        return dataclasses.replace(self, hull=hull, gap=gap)


# half the listing margin: the slab over which edges' x-ranges are taken (covers every point of a strip)
_CLIP = _MARGIN / 2
# strips of at most this many chunks get a free-gap summary (grouped by chunk count)
_GAP_CHUNKS = (1, 2, 4)
# rounding allowance of the x-ranges, relative to the coordinate scale
_GAP_REL = 1e-9


def _free_gaps(chunks, chunk_first, chunk_count, num_strips, y0, height, scale, *, need=None):
    """Hull ``[2, S]`` and widest inside free gap ``[2, S]`` of every strip (see the module docstring), or
    only of the strips where ``need`` (bool ``[S]``) is set.

    Strips of up to `_GAP_CHUNKS` chunks get a summary; the others decide nothing (always ray cast).
    """
    S = chunk_count.numel()
    device, dtype = chunks.device, chunks.dtype
    inf = float("inf")
    R = num_strips.numel()
    r = torch.repeat_interleave(torch.arange(R, device=device), num_strips)  # [S] polygon of each strip
    k = (torch.arange(S, device=device) - (torch.cumsum(num_strips, 0) - num_strips)[r]).to(dtype)
    allowance = _GAP_REL * (1.0 + scale)  # scale: the largest |x| + |y| of a vertex
    hull = torch.stack(
        [
            torch.full((S,), -inf, dtype=dtype, device=device),
            torch.full((S,), inf, dtype=dtype, device=device),
        ]
    )
    gap = torch.stack(
        [
            torch.full((S,), inf, dtype=dtype, device=device),
            torch.full((S,), -inf, dtype=dtype, device=device),
        ]
    )
    prev = 0
    for c in _GAP_CHUNKS:
        group = (chunk_count > prev) & (chunk_count <= c)
        sel = (group if need is None else group & need).nonzero().flatten()  # [S']
        prev = c
        if sel.numel() == 0:
            continue
        if c == 1:  # most strips: their one chunk, no padding chunks
            slots = torch.index_select(chunks, 1, torch.index_select(chunk_first, 0, sel))  # [6, S', W]
        else:
            idx = chunk_first[sel, None] + torch.arange(c, device=device)  # [S', c]
            use = torch.arange(c, device=device) < chunk_count[sel, None]
            slots = chunks[:, idx.clamp(max=chunks.shape[1] - 1)]  # [6, S', c, W]
            slots = torch.where(use[None, :, :, None], slots, torch.full_like(slots[:, :1], inf)).flatten(2)
        rs = torch.index_select(r, 0, sel)
        h, base = torch.index_select(height, 0, rs)[:, None], torch.index_select(y0, 0, rs)[:, None]
        ks = torch.index_select(k, 0, sel)[:, None]
        lo_y = base + (ks - _CLIP) * h  # [S', 1] the strip's slab
        hs, gs = _strip_summary(
            slots,
            lo_y,
            lo_y + (1 + 2 * _CLIP) * h,
            base + (ks + 0.5) * h,
            allowance,
        )
        hull[:, sel], gap[:, sel] = hs, gs
    return hull, gap


def _strip_summary(slots, lo_y, hi_y, ymid, allowance):
    """Hull and widest inside free gap ``[2, S']`` of strips from their edges ``slots [6, S', W']``.

    ``lo_y, hi_y`` ``[S', 1]`` bound the strip's slab, ``ymid`` is a line inside it; padding edges are
    at infinity.
    """
    inf = float("inf")
    ax, ay, bx, by, dx, dy = slots  # [S', W'] each
    valid = torch.isfinite(ax)
    ya = torch.maximum(torch.minimum(ay, by), lo_y)
    yb = torch.maximum(torch.minimum(torch.maximum(ay, by), hi_y), ya)
    flat = dy == 0
    slope = dx / torch.where(flat, torch.ones_like(dy), dy)
    xa, xb = ax + (ya - ay) * slope, ax + (yb - ay) * slope
    x_lo = torch.where(flat, torch.minimum(ax, bx), torch.minimum(xa, xb))
    x_hi = torch.where(flat, torch.maximum(ax, bx), torch.maximum(xa, xb))
    x_lo = torch.where(valid, x_lo - allowance, torch.full_like(x_lo, inf))
    x_hi = torch.where(valid, x_hi + allowance, torch.full_like(x_hi, -inf))
    straddle = (((ay > ymid) != (by > ymid)) & valid).to(torch.int64)
    x_lo, order = torch.sort(x_lo, 1)  # [S', W'] by left end
    x_hi, straddle = torch.gather(x_hi, 1, order), torch.gather(straddle, 1, order)
    reach = torch.cummax(x_hi, 1).values  # right end of the first j + 1 ranges
    # straddling edges right of gap j (between ranges j and j + 1): the point is inside when odd
    right = straddle.sum(1, keepdim=True) - torch.cumsum(straddle, 1)  # edges after range j
    g_lo, g_hi = reach[:, :-1], x_lo[:, 1:]  # [S', W' - 1]
    inside = ((right[:, :-1] & 1) == 1) & (g_hi > g_lo) & torch.isfinite(g_hi)
    width = torch.where(inside, g_hi - g_lo, torch.full_like(g_lo, -inf))
    best = width.argmax(1, keepdim=True)  # [S', 1]
    has = torch.gather(inside, 1, best)[:, 0]
    gap_lo = torch.where(has, torch.gather(g_lo, 1, best)[:, 0], torch.full_like(x_lo[:, 0], inf))
    gap_hi = torch.where(has, torch.gather(g_hi, 1, best)[:, 0], torch.full_like(x_lo[:, 0], -inf))
    return torch.stack([x_lo[:, 0], reach[:, -1]]), torch.stack([gap_lo, gap_hi])


def points_in_strips(
    strips: EdgeStrips, polygon: torch.Tensor, px: torch.Tensor, py: torch.Tensor
) -> torch.Tensor:
    """Strict point-in-polygon: free gaps decide most points, the others are ray cast over their strip.

    Points outside a polygon's y-range are outside; the others fall in a strip whose slab holds them.

    Shapes:
        polygon int64 [n] (index into the strips' polygons), px, py [n, K] -> inside bool [n, K]
    """
    n, K = px.shape
    sid = strips.strip_of(polygon, py)  # [n * K]
    strips = strips.summarised(sid)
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

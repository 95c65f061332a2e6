"""Map polygons prepared for strict point-in-polygon of groups of points (pure torch, float64, any device).

Point-in-polygon is strict (a point on the boundary is outside, as GEOS ``contains`` / ``within``).
Convex polygons are tested by half-planes, first for whole boxes holding the groups of points of a chunk
of steps, then point by point where a chunk's box straddles an edge; non-convex polygons through their
edge strips (`spatial_index.EdgeStrips`; horizontal strips, or vertical ones for polygons that vertical lines
cross less often, stored with x and y swapped). The group-level decisions only skip work: every answer
is the per-point answer.

Example:
    >>> import torch
    >>> from explorevla_rl.scoring.area_polygons import PolygonSet, polygon_pair_bits
    >>> square = torch.tensor([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]], dtype=torch.float64)
    >>> ps = PolygonSet.build(square[None, None], torch.tensor([[4]]), torch.tensor([[True]]))
    >>> pts = torch.tensor([[[[1.0, 1.0], [2.0, 1.0], [0.5, 0.5]]]], dtype=torch.float64)  # [n, T, K, 2]
    >>> polygon_pair_bits(pts, torch.tensor([0]), ps)[2].tolist()  # bits 0 and 2: the edge point is outside
    [5]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from explorevla_rl.scoring.geometry import OBB
from explorevla_rl.scoring.spatial_index import EdgeStrips, points_in_strips

__all__ = ["PolygonSet", "points_in_polygon_set", "polygon_pair_bits"]


def _scatter_extreme(size: int, index: torch.Tensor, values: torch.Tensor, reduce: str) -> torch.Tensor:
    """Per-index min or max of ``values [M, 2]`` into ``[size, 2]`` (+-inf where an index has none)."""
    fill = float("inf") if reduce == "amin" else -float("inf")
    out = torch.full((size, values.shape[-1]), fill, dtype=values.dtype, device=values.device)
    return out.scatter_reduce(0, index[:, None].expand_as(values), values, reduce=reduce, include_self=True)


@dataclass
class PolygonSet:
    """Polygons of a batch of scenes, prepared for sparse strict point-in-polygon queries.

    Convex polygons with at most ``max_convex_edges`` edges are stored as half-planes (inside iff
    ``a x + b y + c > 0`` for every edge); the others by ray casting over the edges of the horizontal
    strip a point falls in (`spatial_index.EdgeStrips`). Polygons are addressed by ``scene * Q + polygon``;
    only real vertices are processed.

    Shapes:
        polygon_box [B * Q, 4] (xmin, ymin, xmax, ymax; empty for padding); polygon_axis [B * Q, 2] (unit
        direction of the longest edge) and polygon_span [B * Q, 4] (min / max along it and across it: an
        oriented bounding box); convex bool [B * Q];
        halfplanes [3, B * Q, Ec] (a, b, c); ray_index int64 [B * Q] (row of each ray-cast polygon in
        ``strips``, -1 for the others); ray_swap bool [R] (the ray-cast polygon's strips are of its
        mirror image: x and y swapped, for strips across the axis lines cross fewer edges along)

    Example:
        >>> import torch
        >>> square = torch.tensor([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]], dtype=torch.float64)
        >>> ps = PolygonSet.build(square[None, None], torch.tensor([[4]]), torch.tensor([[True]]))
        >>> pts = torch.tensor([[[[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]]]], dtype=torch.float64)  # [n, T, K, 2]
        >>> flat, q, inside = points_in_polygon_set(pts, torch.tensor([0]), ps)
        >>> flat.tolist(), q.tolist(), inside.tolist()
        ([0], [0], [[True, False, False]])
    """

    num_polygons: int
    polygon_box: torch.Tensor
    polygon_axis: torch.Tensor
    polygon_span: torch.Tensor
    convex: torch.Tensor
    halfplanes: torch.Tensor
    ray_index: torch.Tensor
    ray_swap: torch.Tensor
    strips: EdgeStrips

    @classmethod
    def build(
        cls,
        polygon_xy: torch.Tensor,
        num_vertices: torch.Tensor,
        valid: torch.Tensor,
        *,
        strips_per_edge: float = 2.0,
        max_convex_edges: int = 8,
        origin: torch.Tensor | None = None,
        summarise: bool = True,
    ) -> PolygonSet:
        """From padded rings ``polygon_xy [B, Q, V, 2]``, vertex counts ``[B, Q]`` and validity ``[B, Q]``.

        With ``origin [B, 2]`` the polygons are stored relative to it (only real vertices are shifted).
        ``summarise=False`` leaves the strips' free-gap summaries to the queries, which build those of
        the strips they use (`spatial_index.EdgeStrips.summarised`): cheaper for one query.
        """
        B, Q, V, _ = polygon_xy.shape
        device, dtype = polygon_xy.device, polygon_xy.dtype
        P = B * Q
        Ec = max_convex_edges
        idx = torch.arange(V, device=device)
        nv = num_vertices.clamp(min=0, max=V)
        real = (idx < nv[..., None]) & valid[..., None]  # [B, Q, V]
        b, q, v = real.nonzero(as_tuple=True)  # sorted by polygon, then vertex
        bq = b * Q + q
        nxt = torch.where(v + 1 < torch.index_select(nv.reshape(-1), 0, bq), v + 1, torch.zeros_like(v))
        flat_xy = polygon_xy.reshape(-1, 2)  # [B * Q * V, 2]
        start = torch.index_select(flat_xy, 0, bq * V + v)  # [Ne, 2]
        end = torch.index_select(flat_xy, 0, bq * V + nxt)
        if origin is not None:
            shift = torch.index_select(origin, 0, b)
            start, end = start - shift, end - shift
        ok = (end != start).any(-1)  # drop zero-length edges
        pid = (b * Q + q)[ok]
        start, end = start[ok], end[ok]
        d = end - start
        lo = _scatter_extreme(P, pid, start, "amin")
        hi = _scatter_extreme(P, pid, start, "amax")
        count = torch.bincount(pid, minlength=P)  # edges per polygon
        # an oriented bounding box along each polygon's longest edge (tight for rotated lanes)
        length = torch.linalg.vector_norm(d, dim=-1)
        longest = torch.zeros(P, dtype=dtype, device=device).scatter_reduce(0, pid, length, "amax")
        edge_id = torch.arange(pid.numel(), device=device)
        is_long = length == longest[pid]
        first_long = torch.full((P,), pid.numel(), dtype=torch.int64, device=device).scatter_reduce(
            0, pid[is_long], edge_id[is_long], "amin"
        )
        has_edges = first_long < pid.numel()
        axis = torch.zeros(P, 2, dtype=dtype, device=device)
        axis[:, 0] = 1.0
        pick = first_long[has_edges]
        axis[has_edges] = d[pick] / length[pick, None]
        normal = torch.stack([-axis[:, 1], axis[:, 0]], -1)
        proj = torch.stack([(start * axis[pid]).sum(-1), (start * normal[pid]).sum(-1)], -1)  # [Ne, 2]
        span_lo = _scatter_extreme(P, pid, proj, "amin")
        span_hi = _scatter_extreme(P, pid, proj, "amax")
        first = torch.cumsum(count, 0) - count
        rank = torch.arange(pid.numel(), device=device) - first[pid]
        nxt_e = torch.where(rank + 1 < count[pid], torch.arange(pid.numel(), device=device) + 1, first[pid])
        dn = d[nxt_e]
        cross = d[:, 0] * dn[:, 1] - d[:, 1] * dn[:, 0]
        turn = torch.atan2(cross, (d * dn).sum(-1))
        total = torch.zeros(P, dtype=dtype, device=device).index_add_(0, pid, turn)
        npos = torch.bincount(pid[cross > 0], minlength=P)
        nneg = torch.bincount(pid[cross < 0], minlength=P)
        convex = (
            ((npos == 0) | (nneg == 0))
            & ((total.abs() - 2 * math.pi).abs() < 1e-6)
            & (count <= Ec)
            & (count >= 3)
        )
        # half-planes, oriented so that inside is positive; short rings repeat their first edge
        sign = torch.sign(total)[pid]
        hp_e = torch.stack(
            [-sign * d[:, 1], sign * d[:, 0], sign * (d[:, 1] * start[:, 0] - d[:, 0] * start[:, 1])], -1
        ) / torch.linalg.vector_norm(d, dim=-1, keepdim=True)  # [Ne, 3], unit normals: values are distances
        halfplanes = torch.zeros(P, Ec, 3, dtype=dtype, device=device)
        has = count > 0
        halfplanes[has] = hp_e[first[has]][:, None, :].expand(-1, Ec, 3)
        conv_e = convex[pid] & (rank < Ec)
        halfplanes[pid[conv_e], rank[conv_e]] = hp_e[conv_e]
        used = int(count[convex].max()) if bool(convex.any()) else 1
        halfplanes = halfplanes[:, :used].permute(2, 0, 1).contiguous()  # [3, P, Ec] (a, b, c planes)
        # ray casting for the other polygons, over the edges of the horizontal strip a point falls in
        ray_poly = (~convex & (count > 0)).nonzero().flatten()  # [R]
        ray_index = torch.full((P,), -1, dtype=torch.int64, device=device)
        ray_index[ray_poly] = torch.arange(ray_poly.numel(), device=device)
        ray = ~convex[pid]
        # strips across the axis that lines cross fewer edges along: a horizontal line crosses
        # sum|dy| / y-range edges on average, a vertical one sum|dx| / x-range; a polygon whose vertical
        # lines cross fewer is stored with x and y swapped (exact: the same test of the mirrored polygon)
        ad = d.abs()
        sum_d = torch.zeros(P, 2, dtype=dtype, device=device).index_add_(0, pid, ad)  # [P, 2]
        extent = hi - lo  # [P, 2]
        swap = sum_d[:, 1] * extent[:, 0] > sum_d[:, 0] * extent[:, 1]  # [P]
        ray_swap = swap[ray_poly]  # [R]
        swap_e = swap[pid[ray]][:, None]  # [Nr, 1]
        rs, re = start[ray], end[ray]
        strips = EdgeStrips.build(
            torch.where(swap_e, rs.flip(-1), rs),
            torch.where(swap_e, re.flip(-1), re),
            ray_index[pid[ray]],
            ray_poly.numel(),
            strips_per_edge=strips_per_edge,
            summarise=summarise,
        )
        return cls(
            num_polygons=Q,
            polygon_box=torch.cat([lo, hi], -1),
            polygon_axis=axis,
            polygon_span=torch.cat([span_lo, span_hi], -1),
            convex=convex,
            halfplanes=halfplanes,
            ray_index=ray_index,
            ray_swap=ray_swap,
            strips=strips,
        )


# rows of the exact tests processed at once: temporaries stay in cache (2^13 to 2^15 measured best,
# 2^16 about 5 % slower in the whole scorer, more when other jobs share the cache)
_BLOCK = 1 << 14


def _rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[index]`` for an int64 ``index [M]`` along dim 0 (``index_select``: much faster on CPU)."""
    return torch.index_select(x, 0, index)


def points_in_polygon_set(
    points: torch.Tensor, scene_index: torch.Tensor, polygons: PolygonSet, *, bounds: OBB | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Strict point-in-polygon for groups of nearby points against every polygon of their scene.

    Points come in groups (e.g. the corners, centre and rear axle of one ego box at one step). Only
    (group, polygon) pairs whose bounding boxes overlap are tested, so the answer is sparse: every
    pair not listed has all its points outside. See `polygon_pair_bits` for ``bounds``.

    Shapes:
        points [n, T, K, 2], scene_index int64 [n] -> group int64 [M] (flat index n * T + t),
        polygon int64 [M], inside bool [M, K]
    """
    K = points.shape[2]
    group, pid, bits = polygon_pair_bits(points, scene_index, polygons, bounds=bounds)
    shifts = torch.arange(K, device=points.device)
    inside = ((bits[:, None] >> shifts) & 1) == 1  # [M, K]
    return group, pid % polygons.num_polygons, inside


def _bits(inside: torch.Tensor) -> torch.Tensor:
    """Pack bool ``[M, K]`` into int64 ``[M]`` (bit k set when point k is inside)."""
    K = inside.shape[-1]
    weights = torch.tensor([1 << k for k in range(K)], dtype=torch.int64, device=inside.device)
    return (inside.to(torch.int64) * weights).sum(-1)


# rounding allowance of the group-level half-plane decisions, relative to the coordinate scale (the
# rounding error of a point's half-plane value is below ~20 ulp = 5e-15 of it)
_DECIDE_REL = 1e-10


# steps per chunk of the convex test: a chunk's bounding box decides all its steps when it can
_CHUNK_STEPS = 8


def _halfplane_bounds(hx: torch.Tensor, hy: torch.Tensor, hc: torch.Tensor, box: OBB):
    """Least value over the box of the smallest half-plane value, and the smallest over edges of the
    box's largest value (the box is inside every half-plane when the first is > 0, outside one when the
    second is < 0).

    Shapes:
        hx, hy, hc [k, Ec] (unit normals and offsets), box fields [k, L] (half extents may be floats)
        -> low, high [k, L]
    """
    low = high = None
    scalar = not torch.is_tensor(box.half_width)
    for e in range(hx.shape[-1]):
        ex, ey, ec = hx[:, e, None], hy[:, e, None], hc[:, e, None]  # [k, 1]
        v0 = torch.addcmul(torch.addcmul(ec, box.cx, ex), box.cy, ey)  # [k, L] the box centre's value
        along = torch.addcmul(ex * box.cos, ey, box.sin).abs() * box.half_length  # support along the normal
        across = torch.addcmul(ey * box.cos, -ex, box.sin).abs()
        support = (
            torch.add(along, across, alpha=box.half_width)
            if scalar
            else along.addcmul_(across, box.half_width)
        )
        lo_e, hi_e = v0 - support, v0 + support
        low = lo_e if low is None else torch.minimum(low, lo_e)
        high = hi_e if high is None else torch.minimum(high, hi_e)
    return low, high


def _chunk_boxes(cx, cy, cos, sin, half_l, half_w, steps: int) -> OBB:
    """Boxes holding the boxes of ``steps`` consecutive steps, oriented as each chunk's first step.

    Shapes:
        cx, cy, cos, sin [n, T]; half_l, half_w float or [n, T] -> fields [n, ceil(T / steps)]
    """
    n, T = cx.shape
    C = -(-T // steps)
    pad = C * steps - T
    scalar = not torch.is_tensor(half_l) and not torch.is_tensor(half_w)
    fields = [cx, cy, cos, sin] + ([] if scalar else [half_l, half_w])
    stacked = torch.stack([torch.as_tensor(f, dtype=cx.dtype, device=cx.device).expand(n, T) for f in fields])
    if pad:  # the last step repeated as padding
        stacked = torch.cat([stacked, stacked[..., -1:].expand(-1, -1, pad)], -1)
    stacked = stacked.reshape(len(fields), n, C, steps)  # [F, n, C, steps]
    x, y, c, s = stacked[:4]
    cr, sr = c[..., :1], s[..., :1]  # [n, C, 1] reference heading
    dx, dy = x - x[..., :1], y - y[..., :1]
    along = torch.addcmul(dx * cr, dy, sr)  # centres in the chunk frame
    across = torch.addcmul(dy * cr, dx, sr, value=-1)
    cd = torch.addcmul(c * cr, s, sr).abs_()  # |cos|, |sin| of the heading change
    sd = torch.addcmul(s * cr, c, sr, value=-1).abs_()
    if scalar:  # each step box's extents in the chunk frame
        ex, ey = torch.add(cd * half_l, sd, alpha=half_w), torch.add(sd * half_l, cd, alpha=half_w)
    else:
        hl, hw = stacked[4], stacked[5]
        ex, ey = torch.addcmul(hl * cd, hw, sd), torch.addcmul(hl * sd, hw, cd)
    a_lo, a_hi = (along - ex).amin(-1), (along + ex).amax(-1)  # [n, C]
    b_lo, b_hi = (across - ey).amin(-1), (across + ey).amax(-1)
    am, bm = (a_lo + a_hi) / 2, (b_lo + b_hi) / 2
    cr, sr = cr[..., 0], sr[..., 0]
    x0, y0 = x[..., 0], y[..., 0]
    return OBB(
        torch.addcmul(x0, am, cr) - bm * sr,
        torch.addcmul(y0, am, sr) + bm * cr,
        cr,
        sr,
        (a_hi - a_lo) / 2,
        (b_hi - b_lo) / 2,
    )


def polygon_pair_bits(
    points: torch.Tensor | tuple[torch.Tensor, torch.Tensor],
    scene_index: torch.Tensor,
    polygons: PolygonSet,
    *,
    bounds: OBB | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Strict point-in-polygon of groups of points, packed: bit ``k`` of ``bits`` is point ``k`` inside.

    ``bounds`` (optional, fields ``[n, T]``) are boxes that contain every point of their group up to
    rounding (e.g. the ego box for its corners, centre and rear axle); without them the groups' axis-aligned
    bounding boxes are used. Convex polygons: a box inside every half-plane by more than a rounding
    allowance has all its points inside, one outside a half-plane by more than it has none; this is asked
    of a box holding `_CHUNK_STEPS` consecutive steps' boxes, and the steps of the remaining (chunk,
    polygon) pairs test each point (a per-step box test in between measured slower), so the answer is the
    per-point answer; steps with no point inside are left out. Non-convex polygons (after a per-step
    bounding-box test) go point by point through their strips' free gaps and ray casting
    (`spatial_index.points_in_strips`).

    ``points`` may also be given as contiguous ``(x, y)`` tensors ``[n, T, K]`` each.

    Shapes:
        points [n, T, K, 2] (K <= 62), scene_index int64 [n] -> group int64 [M] (flat index n * T + t),
        polygon int64 [M] (flat ``scene * Q + polygon``), bits int64 [M]
    """
    if isinstance(points, tuple):
        pts_x, pts_y = points
    else:
        pts_x, pts_y = points[..., 0].contiguous(), points[..., 1].contiguous()  # [n, T, K]
    n, T, K = pts_x.shape
    if K > 62:
        raise ValueError(f"polygon_pair_bits packs at most 62 points per group, got K = {K}")
    Q = polygons.num_polygons
    device = pts_x.device
    full = (1 << K) - 1
    lox, loy, hix, hiy = pts_x.amin(-1), pts_y.amin(-1), pts_x.amax(-1), pts_y.amax(-1)  # [n, T]
    grp_lo, grp_hi = torch.stack([lox, loy], -1), torch.stack([hix, hiy], -1)  # [n, T, 2]
    cenx, ceny = (lox + hix) / 2, (loy + hiy) / 2  # [n, T]; every point of a group is within `radius`
    radius = torch.linalg.vector_norm(grp_hi - grp_lo, dim=-1) / 2 + 1e-9  # [n, T]
    if bounds is None:
        bounds = OBB(
            cenx, ceny, torch.ones_like(cenx), torch.zeros_like(cenx), (hix - lox) / 2, (hiy - loy) / 2
        )
    scalar_half = not torch.is_tensor(bounds.half_length) and not torch.is_tensor(bounds.half_width)
    if scalar_half:  # one box size for every group (the ego): no [n, T] half-extent tensors
        half_l, half_w = float(bounds.half_length), float(bounds.half_width)
    else:
        half_l, half_w = (
            torch.as_tensor(h, dtype=pts_x.dtype, device=device).expand(n, T).contiguous()
            for h in (bounds.half_length, bounds.half_width)
        )
    bcx, bcy, bcos, bsin = (
        x.expand(n, T).contiguous() for x in (bounds.cx, bounds.cy, bounds.cos, bounds.sin)
    )
    # level 1: (row, polygon) pairs whose whole-row bounding boxes overlap
    row_lo, row_hi = grp_lo.amin(1), grp_hi.amax(1)  # [n, 2]
    pids = scene_index[:, None] * Q + torch.arange(Q, device=device)  # [n, Q]
    box = _rows(polygons.polygon_box, pids.flatten()).reshape(n, Q, 4)
    row_ok = (
        (row_lo[:, None, 0] <= box[..., 2])
        & (row_hi[:, None, 0] >= box[..., 0])
        & (row_lo[:, None, 1] <= box[..., 3])
        & (row_hi[:, None, 1] >= box[..., 1])
    )  # [n, Q]
    pr, pq = row_ok.nonzero(as_tuple=True)
    pp = scene_index[pr] * Q + pq  # polygon id per pair
    is_convex = polygons.convex[pp]  # [P1]
    groups, polys, bits = [], [], []
    # convex polygons: half-plane tests of the group's box decide most (pair, step)s; the others test
    # every point
    hx, hy, hc = polygons.halfplanes  # [P, Ec] each
    px, py = pts_x.reshape(n * T, K), pts_y.reshape(n * T, K)
    chunk = _chunk_boxes(bcx, bcy, bcos, bsin, half_l, half_w, _CHUNK_STEPS)  # fields [n, C]
    scale = (chunk.cx.abs() + chunk.cy.abs() + chunk.half_length + chunk.half_width).amax() if n * T else 0.0
    allowance = _DECIDE_REL * (1.0 + scale + hc.abs().amax()) if hc.numel() else scale
    cv = is_convex.nonzero().flatten()  # convex (row, polygon) pairs
    L = _CHUNK_STEPS
    offsets = torch.arange(L, device=device)
    block = max(1, _BLOCK // chunk.cx.shape[1])
    for i in range(0, cv.numel(), block):
        ks = cv[i : i + block]
        ps = _rows(pp, ks)
        rk = _rows(pr, ks)
        hxs, hys, hcs = (_rows(h, ps) for h in (hx, hy, hc))  # [k, Ec]
        # chunks of steps: wholly inside every half-plane (all bits), outside one (not listed), or neither
        c_box = OBB(
            *(
                _rows(x, rk)
                for x in (chunk.cx, chunk.cy, chunk.cos, chunk.sin, chunk.half_length, chunk.half_width)
            )
        )  # [k, C]
        low_c, high_c = _halfplane_bounds(hxs, hys, hcs, c_box)  # [k, C]
        inside_c = low_c > allowance
        for keep, decided in ((inside_c, True), ((high_c >= -allowance) & ~inside_c, False)):
            kc, cc = keep.nonzero(as_tuple=True)
            steps = cc[:, None] * L + offsets  # [c, L]
            real = steps < T
            kk = kc[:, None].expand(-1, L)[real]  # [u] (pair, step) of the chunks' real steps
            g = _rows(rk, kk) * T + steps[real]
            if decided:
                bits.append(torch.full_like(g, full))
                groups.append(g)
                polys.append(_rows(ps, kk))
                continue
            # the steps of undecided chunks: every point (cheaper than a per-step box test first)
            hc3, hx3, hy3 = (_rows(h, kk)[:, None, :] for h in (hcs, hxs, hys))  # [u, 1, Ec]
            val = torch.addcmul(hc3, _rows(px, g)[:, :, None], hx3)  # [u, K, Ec]
            val.addcmul_(_rows(py, g)[:, :, None], hy3)
            bit = _bits(val.amin(-1) > 0)
            some = (bit != 0).nonzero().flatten()  # steps with no point inside add nothing
            bits.append(_rows(bit, some))
            groups.append(_rows(g, some))
            polys.append(_rows(ps, _rows(kk, some)))
    # other polygons: per step, the axis-aligned and the oriented box of the polygon, then ray casting over
    # the edges of each point's strip
    nc = (~is_convex).nonzero().flatten()  # non-convex (row, polygon) pairs
    pr, pp = _rows(pr, nc), _rows(pp, nc)  # [P2]
    b1 = _rows(polygons.polygon_box, pp)  # [P2, 4]
    glx, gly, ghx, ghy, cx, cy, rad = (_rows(x, pr) for x in (lox, loy, hix, hiy, cenx, ceny, radius))
    axis = _rows(polygons.polygon_axis, pp)  # [P2, 2]
    span = _rows(polygons.polygon_span, pp)  # [P2, 4]
    ax0, ax1 = axis[:, 0, None], axis[:, 1, None]
    along = cx * ax0 + cy * ax1  # [P2, T]
    across = cy * ax0 - cx * ax1
    ok = (
        (glx <= b1[:, 2, None])
        & (ghx >= b1[:, 0, None])
        & (gly <= b1[:, 3, None])
        & (ghy >= b1[:, 1, None])
        & (along >= span[:, 0, None] - rad)
        & (along <= span[:, 2, None] + rad)
        & (across >= span[:, 1, None] - rad)
        & (across <= span[:, 3, None] + rad)
    )  # [P2, T]
    kp, tp = ok.nonzero(as_tuple=True)  # every candidate (pair, step)
    g = _rows(pr, kp) * T + tp
    pc = _rows(pp, kp)
    r = _rows(polygons.ray_index, pc)  # [C]

    def block_points(i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        gs, rs = g[i : i + _BLOCK], r[i : i + _BLOCK]
        x, y = _rows(px, gs), _rows(py, gs)  # [c, K]
        swap = _rows(polygons.ray_swap, rs)[:, None]  # [c, 1] mirrored polygons take mirrored points
        return rs, torch.where(swap, y, x), torch.where(swap, x, y)

    strips = polygons.strips
    if strips.hull is None:  # summaries of the strips these points fall in only (built lazily)
        sids = [strips.strip_of(rs, y) for rs, _, y in map(block_points, range(0, g.numel(), _BLOCK))]
        strips = strips.summarised(torch.cat(sids) if sids else r[:0])
    for i in range(0, g.numel(), _BLOCK):
        rs, x, y = block_points(i)
        bits.append(_bits(points_in_strips(strips, rs, x, y)))  # [c]
    groups.append(g)
    polys.append(pc)
    if not bits:
        bits.append(torch.zeros(0, dtype=torch.int64, device=device))
    return torch.cat(groups), torch.cat(polys), torch.cat(bits)

"""Geometry against shapely (the library NAVSIM uses) on random and hand-made shapes."""

import math

import pytest
import shapely
import torch
from shapely.geometry import LineString, Point, Polygon

from explorevla_rl.scoring import area_polygons as AP
from explorevla_rl.scoring import geometry as G

F64 = torch.float64


def _obb(x, y, h, length, width):
    return G.OBB.from_pose(torch.tensor([x, y, h], dtype=F64), length, width)


def test_ego_footprint_matches_pacifica():
    corners, center = G.ego_footprint(torch.tensor([[10.0, 5.0, math.pi / 2]], dtype=F64))
    assert center[0].tolist() == pytest.approx([10.0, 5.0 + 1.461])
    fl, _rl, rr, _fr = corners[0].tolist()
    assert fl == pytest.approx([10.0 - 1.1485, 5.0 + 4.049])
    assert rr == pytest.approx([10.0 + 1.1485, 5.0 - 1.127])
    assert pytest.approx(1.461) == G.EGO_REAR_AXLE_TO_CENTER_M


def test_boxes_touching_intersect():
    a = _obb(0, 0, 0, 2, 2)
    assert G.obb_intersects(a, _obb(2.0, 0, 0, 2, 2)).item()  # shared edge
    assert G.obb_intersects(a, _obb(2.0, 2.0, 0, 2, 2)).item()  # shared corner
    assert not G.obb_intersects(a, _obb(2.0 + 1e-9, 0, 0, 2, 2)).item()


def test_boxes_match_shapely_random():
    g = torch.Generator().manual_seed(1)
    n = 3000
    p = torch.rand(n, 2, 3, generator=g, dtype=F64) * torch.tensor([8.0, 8.0, 2 * math.pi], dtype=F64)
    size = 0.5 + torch.rand(n, 2, 2, generator=g, dtype=F64) * 4
    a = G.OBB.from_pose(p[:, 0], size[:, 0, 0], size[:, 0, 1])
    b = G.OBB.from_pose(p[:, 1], size[:, 1, 0], size[:, 1, 1])
    ours = G.obb_intersects(a, b)
    ca, cb = a.corners(), b.corners()
    ref = [Polygon(ca[i].tolist()).intersects(Polygon(cb[i].tolist())) for i in range(n)]
    assert ours.tolist() == ref
    assert 0 < sum(ref) < n


def test_segment_as_degenerate_box():
    box = _obb(0, 0, 0, 2, 2)
    seg = G.OBB(
        torch.tensor(0.0, dtype=F64),
        torch.tensor(1.5, dtype=F64),
        torch.tensor(1.0, dtype=F64),
        torch.tensor(0.0, dtype=F64),
        2.0,
        0.0,
    )  # x in [-2, 2] at y = 1.5
    assert not G.obb_intersects(seg, box).item()
    seg.cy = torch.tensor(1.0, dtype=F64)  # touches the top edge
    assert G.obb_intersects(seg, box).item()


def _square(x0=0.0, y0=0.0, s=2.0):
    return [[x0, y0], [x0 + s, y0], [x0 + s, y0 + s], [x0, y0 + s]]


def _polygon_set(rings):
    V = max(len(r) for r in rings)
    xy = torch.zeros(1, len(rings), V, 2, dtype=F64)
    for q, r in enumerate(rings):
        t = torch.tensor(r, dtype=F64)
        xy[0, q, : len(r)] = t
        xy[0, q, len(r) :] = t[-1]
    nv = torch.tensor([[len(r) for r in rings]])
    return AP.PolygonSet.build(xy, nv, torch.ones(1, len(rings), dtype=torch.bool))


def _dense(points, rings):
    """Dense [n, T, Q, K] answer from the sparse one."""
    n, T, K, _ = points.shape
    group, poly, inside = AP.points_in_polygon_set(
        points, torch.zeros(n, dtype=torch.int64), _polygon_set(rings)
    )
    out = torch.zeros(n * T, len(rings), K, dtype=torch.bool)
    out[group, poly] = inside
    return out.reshape(n, T, len(rings), K)


def test_point_in_polygon_is_strict():
    pts = torch.tensor([[[[1.0, 1.0], [2.0, 1.0], [0.0, 0.0], [1.0, 2.0], [2.5, 0.5]]]], dtype=F64)
    ell = [[0, 0], [4, 0], [4, 1], [1, 1], [1, 4], [0, 4]]  # non-convex: ray casting
    inside = _dense(pts, [_square(), ell])
    assert inside[0, 0, 0].tolist() == [True, False, False, False, False]  # boundary and vertex: outside
    assert inside[0, 0, 1].tolist() == [False, False, False, False, True]


def test_point_in_polygon_matches_shapely_random():
    g = torch.Generator().manual_seed(2)
    rings = [
        _square(0, 0, 5),
        [[0, 0], [6, 0], [6, 6], [3, 2], [0, 6]],  # convex, non-convex
        [[math.cos(a) * 3 + 4, math.sin(a) * 2 + 4] for a in torch.linspace(0, 6.0, 40).tolist()],
        [[1, 1], [9, 1], [9, 2], [2, 2], [2, 8], [1, 8]],
    ]
    pts = torch.rand(50, 7, 6, 2, generator=g, dtype=F64) * 10 - 0.5
    ours = _dense(pts, rings)
    flat = pts.reshape(-1, 2).numpy()
    for q, ring in enumerate(rings):
        ref = shapely.contains_xy(Polygon(ring), flat[:, 0], flat[:, 1])
        assert ours[..., q, :].reshape(-1).tolist() == ref.tolist(), f"polygon {q}"


def test_box_intersects_polygon_matches_shapely():
    g = torch.Generator().manual_seed(3)
    ring = [[0, 0], [6, 0], [6, 6], [3, 2], [0, 6]]
    n = 400
    boxes = G.OBB.from_pose(
        torch.rand(n, 3, generator=g, dtype=F64) * torch.tensor([10, 10, 6.3], dtype=F64) - 2, 1.0, 0.5
    )
    corners = boxes.corners()
    t = torch.tensor(ring, dtype=F64)
    start, end = t[None].expand(n, -1, -1), t.roll(-1, 0)[None].expand(n, -1, -1)
    ours = G.box_intersects_polygon(corners, start, end, torch.ones(n, len(ring), dtype=torch.bool))
    poly = Polygon(ring)
    ref = [Polygon(corners[i].tolist()).intersects(poly) for i in range(n)]
    assert ours.tolist() == ref
    # a box entirely inside, and the polygon entirely inside a big box
    big = G.OBB.from_pose(torch.tensor([[3.0, 3.0, 0.0]], dtype=F64), 20.0, 20.0).corners()
    small = G.OBB.from_pose(torch.tensor([[1.0, 1.0, 0.0]], dtype=F64), 0.5, 0.5).corners()
    one = torch.ones(1, len(ring), dtype=torch.bool)
    assert G.box_intersects_polygon(big, start[:1], end[:1], one).item()
    assert G.box_intersects_polygon(small, start[:1], end[:1], one).item()


def test_segments_touching_count():
    p = torch.tensor([[0.0, 0.0], [2.0, 0.0]], dtype=F64)
    assert G.segments_intersect(
        p[0], p[1], torch.tensor([2.0, 0.0], dtype=F64), torch.tensor([3.0, 1.0], dtype=F64)
    ).item()
    assert G.segments_intersect(
        p[0], p[1], torch.tensor([1.0, 0.0], dtype=F64), torch.tensor([5.0, 0.0], dtype=F64)
    ).item()  # collinear overlap
    assert not G.segments_intersect(
        p[0], p[1], torch.tensor([2.1, 0.0], dtype=F64), torch.tensor([5.0, 0.0], dtype=F64)
    ).item()


def test_polyline_project_and_distance_match_shapely():
    g = torch.Generator().manual_seed(4)
    xs = torch.linspace(0, 60, 90, dtype=F64)
    line = torch.stack([xs, 3 * torch.sin(xs / 7)], -1)  # [C, 2]
    pts = torch.rand(1, 300, 2, generator=g, dtype=F64) * torch.tensor(
        [70.0, 12.0], dtype=F64
    ) - torch.tensor([5.0, 6.0], dtype=F64)
    valid = torch.ones(1, len(xs), dtype=torch.bool)
    sid = torch.zeros(1, dtype=torch.int64)
    ours = G.polyline_project(pts, sid, line[None], valid)[0]
    ls = LineString(line.tolist())
    ref = torch.tensor([ls.project(Point(*p)) for p in pts[0].tolist()], dtype=F64)
    assert torch.allclose(ours, ref, atol=1e-9)
    near = G.polyline_distance_within(pts, sid, line[None], valid, 0.5)[0]
    dist = torch.tensor([ls.distance(Point(*p)) for p in pts[0].tolist()], dtype=F64)
    assert near.tolist() == (dist <= 0.5).tolist()


def test_polyline_project_first_minimum_on_ties():
    # a U-turn: the point is equally close to both legs; shapely takes the first
    line = torch.tensor([[[0.0, 1.0], [10.0, 1.0], [10.0, -1.0], [0.0, -1.0]]], dtype=F64)
    s = G.polyline_project(
        torch.tensor([[[5.0, 0.0]]], dtype=F64),
        torch.zeros(1, dtype=torch.int64),
        line,
        torch.ones(1, 4, dtype=torch.bool),
    )
    assert s.item() == pytest.approx(LineString(line[0].tolist()).project(Point(5.0, 0.0)))
    assert s.item() == pytest.approx(5.0)

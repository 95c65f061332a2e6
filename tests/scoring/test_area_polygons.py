"""Map polygons: packed point-in-polygon with group boxes equals shapely's strict contains point by point."""

import math

import numpy as np
import shapely
import torch
from shapely.geometry import Polygon

from explorevla_rl.scoring import area_polygons as AP
from explorevla_rl.scoring import geometry as G

F64 = torch.float64

RINGS = [
    [[0, 0], [4, 0], [4, 4], [0, 4]],  # axis-aligned square
    [[10, 0], [14, 1], [13, 5], [9, 4]],  # rotated quad
    [[0, 10], [3, 10], [6, 10], [6, 13], [0, 13]],  # collinear vertex on the bottom edge
    [[20, 0], [23, 0], [25, 2], [25, 5], [22, 7], [19, 5], [18, 2]],  # heptagon
    [[0, 20], [8, 20], [8, 22], [2, 22], [2, 28], [0, 28]],  # L: non-convex
    [[10, 20], [20, 20], [20, 21], [11, 21], [11, 30], [10, 30]],  # thin non-convex, long edges
]


def _polygon_set(rings):
    V = max(len(r) for r in rings)
    xy = torch.zeros(1, len(rings), V, 2, dtype=F64)
    for q, r in enumerate(rings):
        t = torch.tensor(r, dtype=F64)
        xy[0, q, : len(r)] = t
        xy[0, q, len(r) :] = t[-1]
    nv = torch.tensor([[len(r) for r in rings]])
    return AP.PolygonSet.build(xy, nv, torch.ones(1, len(rings), dtype=torch.bool))


def _box_points(box: G.OBB) -> torch.Tensor:
    """Corners, centre and a point on the rear half of the axis: ``[n, T, 6, 2]``."""
    corners = box.corners()  # [n, T, 4, 2]
    center = torch.stack([box.cx, box.cy], -1)
    half = torch.as_tensor(box.half_length, dtype=F64)
    rear = center - 0.5 * torch.stack([half * box.cos, half * box.sin], -1)
    return torch.cat([corners, center[..., None, :], rear[..., None, :]], -2)


def _dense(points, bounds, rings):
    n, T, K, _ = points.shape
    group, pid, bits = AP.polygon_pair_bits(
        points, torch.zeros(n, dtype=torch.int64), _polygon_set(rings), bounds=bounds
    )
    out = torch.zeros(n * T, len(rings), dtype=torch.int64)
    out[group, pid] = bits
    inside = ((out[..., None] >> torch.arange(K)) & 1) == 1
    return inside.reshape(n, T, len(rings), K)


def _reference(points, rings):
    flat = points.reshape(-1, 2).numpy()
    ref = np.stack([shapely.contains_xy(Polygon(r), flat[:, 0], flat[:, 1]) for r in rings])
    return torch.from_numpy(ref).T.reshape(*points.shape[:2], points.shape[2], len(rings)).transpose(2, 3)


def test_random_boxes_match_shapely_with_and_without_bounds():
    g = torch.Generator().manual_seed(5)
    n, T = 60, 25
    pose = (
        torch.rand(n, T, 3, generator=g, dtype=F64) * torch.tensor([28.0, 32.0, 2 * math.pi], dtype=F64) - 2
    )
    box = G.OBB.from_pose(pose, 1.0 + 2.0 * torch.rand(n, T, generator=g, dtype=F64), 0.8)
    points = _box_points(box)
    ref = _reference(points, RINGS)
    assert 0 < int(ref.sum()) < ref.numel()
    assert torch.equal(_dense(points, box, RINGS), ref)
    assert torch.equal(_dense(points, None, RINGS), ref)
    # the public wrapper agrees
    group, poly, inside = AP.points_in_polygon_set(
        points, torch.zeros(n, dtype=torch.int64), _polygon_set(RINGS), bounds=box
    )
    dense = torch.zeros(n * T, len(RINGS), 6, dtype=torch.bool)
    dense[group, poly] = inside
    assert torch.equal(dense.reshape(n, T, len(RINGS), 6), ref)


def test_boxes_wholly_inside_and_outside_are_decided_per_group():
    """Boxes well inside a polygon give all bits; boxes far outside are not listed at all."""
    box = G.OBB.from_pose(torch.tensor([[[2.0, 2.0, 0.3], [60.0, 60.0, 0.0]]], dtype=F64), 2.0, 1.0)
    points = _box_points(box)
    group, pid, bits = AP.polygon_pair_bits(
        points, torch.zeros(1, dtype=torch.int64), _polygon_set(RINGS[:1]), bounds=box
    )
    assert group.tolist() == [0] and pid.tolist() == [0] and bits.tolist() == [63]


def test_boxes_touching_edges_and_vertices_are_outside_there():
    """Axis-aligned boxes whose corners lie exactly on edges and vertices: those corners are outside."""
    # inside the square with the left side on its left edge; corners on the vertices (0, 0) and (0, 4);
    # a box on the collinear vertex (3, 10) of ring 2; a box straddling the inner corner (2, 22) of the L
    poses = torch.tensor([[[1.0, 2.0, 0.0], [2.0, 2.0, 0.0], [3.0, 11.0, 0.0], [2.0, 22.0, 0.0]]], dtype=F64)
    half = torch.tensor([[1.0, 2.0, 1.0, 1.0]], dtype=F64)
    box = G.OBB(
        poses[..., 0],
        poses[..., 1],
        torch.ones_like(half),
        torch.zeros_like(half),
        half,
        torch.tensor([[2.0, 2.0, 1.0, 1.0]], dtype=F64),
    )
    points = _box_points(box)
    ref = _reference(points, RINGS)
    assert not bool(ref[0, 0, 0, :4].any())  # all four corners on the square's boundary
    assert torch.equal(_dense(points, box, RINGS), ref)
    assert torch.equal(_dense(points, None, RINGS), ref)


def test_far_coordinates_keep_exact_answers():
    """Large coordinates (UTM-like offsets) only widen the rounding allowance: answers stay exact."""
    offset = torch.tensor([412_345.0, 5_678_901.0], dtype=F64)
    rings = [[[x + float(offset[0]), y + float(offset[1])] for x, y in r] for r in RINGS]
    g = torch.Generator().manual_seed(6)
    pose = torch.rand(20, 10, 3, generator=g, dtype=F64) * torch.tensor([28.0, 32.0, 2 * math.pi], dtype=F64)
    pose[..., :2] += offset
    box = G.OBB.from_pose(pose, 3.0, 1.0)
    points = _box_points(box)
    assert torch.equal(_dense(points, box, rings), _reference(points, rings))


def test_chunk_boxes_hold_every_step_box():
    g = torch.Generator().manual_seed(7)
    n, T = 30, 41
    heading = torch.cumsum(torch.randn(n, T, generator=g, dtype=F64) * 0.2, 1)
    x = torch.cumsum(torch.cos(heading), 1)
    y = torch.cumsum(torch.sin(heading), 1)
    box = G.OBB(x, y, torch.cos(heading), torch.sin(heading), 2.588, 1.1485)
    chunk = AP._chunk_boxes(box.cx, box.cy, box.cos, box.sin, box.half_length, box.half_width, 8)  # [n, 6]
    corners = box.corners()  # [n, T, 4, 2]
    c = torch.arange(T) // 8
    dx, dy = corners[..., 0] - chunk.cx[:, c, None], corners[..., 1] - chunk.cy[:, c, None]
    cos, sin = chunk.cos[:, c, None], chunk.sin[:, c, None]
    along, across = dx * cos + dy * sin, dy * cos - dx * sin
    assert bool((along.abs() <= chunk.half_length[:, c, None] + 1e-9).all())
    assert bool((across.abs() <= chunk.half_width[:, c, None] + 1e-9).all())


def test_driving_along_lanes_matches_shapely():
    """Smooth 41-step trajectories along and across lane-like quads: whole chunks are decided inside."""
    lanes = [
        [[-50, -1.75], [300, -1.75], [300, 1.75], [-50, 1.75]],
        [[-50, 1.75], [300, 1.75], [300, 5.25], [-50, 5.25]],
        [[0, -1.75], [40, -1.75], [40, 30], [20, 31], [0, 1.75]],
        [[60, -1.75], [62, -1.75], [62, 1.75], [60, 1.75]],  # a short quad crossed by the trajectories
    ]
    g = torch.Generator().manual_seed(8)
    n, T = 40, 41
    heading = torch.cumsum(torch.randn(n, T, generator=g, dtype=F64) * 0.01, 1)
    speed = 0.5 + 1.5 * torch.rand(n, 1, generator=g, dtype=F64)
    x = torch.cumsum(speed * torch.cos(heading), 1)
    y = torch.cumsum(speed * torch.sin(heading), 1) + (torch.rand(n, 1, generator=g, dtype=F64) - 0.5) * 4
    box = G.OBB(x, y, torch.cos(heading), torch.sin(heading), 2.588, 1.1485)
    points = _box_points(box)
    ref = _reference(points, lanes)
    assert int(ref.all(-1).sum()) > 100  # many steps wholly inside a lane
    assert torch.equal(_dense(points, box, lanes), ref)


def _wavy_lane(length: float, width: float, vertical: bool, offset=(0.0, 0.0)) -> list:
    """A gently curved lane of ``length`` along x (or y): 2 x 21 boundary vertices, non-convex."""
    s = np.linspace(0.0, length, 21)
    c = 1.5 * np.sin(s / length * 2 * math.pi)
    ring = [[u, v - width / 2] for u, v in zip(s, c)] + [[u, v + width / 2] for u, v in zip(s[::-1], c[::-1])]
    if vertical:
        ring = [[v, u] for u, v in ring]
    return [[x + offset[0], y + offset[1]] for x, y in ring]


def test_mirrored_strips_match_shapely():
    """A lane along x is stored mirrored (strips across x), one along y is not: both equal shapely."""
    for offset in ((0.0, 0.0), (412_345.0, 5_678_901.0)):
        rings = [_wavy_lane(60.0, 3.5, False, offset), _wavy_lane(60.0, 3.5, True, offset)] + [
            [[x + offset[0], y + offset[1]] for x, y in r] for r in RINGS[4:]
        ]
        ps = _polygon_set(rings)
        assert ps.ray_swap.tolist()[:2] == [True, False]
        g = torch.Generator().manual_seed(9)
        n, T = 40, 41
        pose = torch.rand(n, T, 3, generator=g, dtype=F64) * torch.tensor(
            [64.0, 64.0, 2 * math.pi], dtype=F64
        )
        pose[..., :2] += torch.tensor(offset, dtype=F64) - 2.0
        box = G.OBB.from_pose(pose, 2.588, 1.1485)
        points = _box_points(box)
        ref = _reference(points, rings)
        assert int(ref[:, :, :2].sum()) > 100
        assert torch.equal(_dense(points, box, rings), ref)
        # points on the mirrored lane's vertices (outside) and near its edge midpoints: as shapely
        ring = torch.tensor(rings[0], dtype=F64)
        on = torch.cat([ring, (ring + ring.roll(-1, 0)) / 2])[None, :, None, :].expand(1, -1, 6, 2)
        ref = _reference(on.contiguous(), rings)
        assert not bool(ref[0, : len(ring), 0].any())
        assert torch.equal(_dense(on.contiguous(), None, rings), ref)

"""Edge strips: the strip-restricted ray casting equals the all-edges test and shapely's strict contains."""

import math

import pytest
import shapely
import torch
from shapely.geometry import Polygon

from explorevla_rl.scoring.spatial_index import EdgeStrips, points_in_strips, ray_cross_and_boundary

F64 = torch.float64

RINGS = [
    [[0, 0], [4, 0], [4, 1], [1, 1], [1, 4], [0, 4]],  # L shape, axis-aligned
    [[1, 1], [9, 1], [9, 2], [2, 2], [2, 8], [1, 8]],
    # a star: many edges in few strips, vertices on strip boundaries
    [
        [
            5 + (4 if i % 2 == 0 else 1.5) * math.cos(i * math.pi / 8),
            5 + (4 if i % 2 == 0 else 1.5) * math.sin(i * math.pi / 8),
        ]
        for i in range(16)
    ],
    [[0, 0], [3, 0], [3, 3], [2, 3], [2, 1], [1, 1], [1, 3], [0, 3]],  # U shape: horizontal edges
]


def _strips(rings, strips_per_edge):
    start = torch.cat([torch.tensor(r, dtype=F64) for r in rings])
    end = torch.cat([torch.tensor(r, dtype=F64).roll(-1, 0) for r in rings])
    polygon = torch.cat([torch.full((len(r),), q, dtype=torch.int64) for q, r in enumerate(rings)])
    return (
        EdgeStrips.build(start, end, polygon, len(rings), strips_per_edge=strips_per_edge),
        start,
        end,
        polygon,
    )


def _all_edges(px, py, start, end, polygon, q):
    """Ray casting over every edge of polygon ``q``: the reference the strips must reproduce."""
    a, b = start[polygon == q], end[polygon == q]
    cross, on_edge = ray_cross_and_boundary(px[:, None], py[:, None], a[:, 0], a[:, 1], b[:, 0], b[:, 1])
    return (cross.sum(-1) % 2 == 1) & ~on_edge.any(-1)


def _probe_points(rings, generator):
    """Random points plus every vertex, edge midpoint and edge quarter point (exactly on the boundary)."""
    pts = [torch.rand(400, 2, generator=generator, dtype=F64) * 11 - 0.5]
    for r in rings:
        a = torch.tensor(r, dtype=F64)
        b = a.roll(-1, 0)
        pts += [a, (a + b) / 2, a + (b - a) / 4]
    return torch.cat(pts)


@pytest.mark.parametrize("strips_per_edge", [0.1, 1.0, 2.0, 7.0])
def test_strips_match_all_edges_and_shapely(strips_per_edge):
    strips, start, end, polygon = _strips(RINGS, strips_per_edge)
    pts = _probe_points(RINGS, torch.Generator().manual_seed(0))
    for q, ring in enumerate(RINGS):
        px, py = pts[:, 0], pts[:, 1]
        ours = points_in_strips(
            strips, torch.full((len(pts),), q, dtype=torch.int64), px[:, None], py[:, None]
        )
        ref = _all_edges(px, py, start, end, polygon, q)
        assert ours[:, 0].tolist() == ref.tolist(), f"polygon {q}"
        want = shapely.contains_xy(Polygon(ring), px.numpy(), py.numpy())
        assert ours[:, 0].tolist() == want.tolist(), f"polygon {q} vs shapely"


def test_strips_boundary_points_are_outside():
    strips, *_ = _strips(RINGS[:1], 2.0)
    # a vertex, an edge midpoint, a point on the reflex corner's edges; then one inside and one outside
    px = torch.tensor([[4.0, 2.0, 1.0, 0.5, 2.0]], dtype=F64)
    py = torch.tensor([[1.0, 0.0, 2.5, 0.5, 2.0]], dtype=F64)
    assert points_in_strips(strips, torch.tensor([0]), px, py).tolist() == [
        [False, False, False, True, False]
    ]


def test_strips_list_every_edge_a_point_can_reach():
    strips, start, end, polygon = _strips(RINGS, 2.0)
    for q in range(len(RINGS)):
        first, count = int(strips.strip_first[q]), int(strips.num_strips[q])
        edges = strips.chunks[
            :,
            strips.chunk_first[first] : strips.chunk_first[first]
            + strips.chunk_count[first : first + count].sum(),
        ]
        # every real edge of the polygon is in at least one of its strips
        listed = {tuple(e) for e in edges[:4].permute(1, 2, 0).reshape(-1, 4).tolist() if math.isfinite(e[0])}
        want = {tuple(torch.cat([a, b]).tolist()) for a, b in zip(start[polygon == q], end[polygon == q])}
        assert want <= listed


def test_degenerate_polygons_never_contain():
    # a flat polygon (zero height): one strip, points on it are on the boundary
    start = torch.tensor([[0.0, 1.0], [3.0, 1.0]], dtype=F64)
    strips = EdgeStrips.build(start, start.roll(-1, 0), torch.zeros(2, dtype=torch.int64), 1)
    px = torch.tensor([[1.0, 5.0, float("nan")]], dtype=F64)
    py = torch.tensor([[1.0, 1.0, 1.0]], dtype=F64)
    assert points_in_strips(strips, torch.tensor([0]), px, py).tolist() == [[False, False, False]]

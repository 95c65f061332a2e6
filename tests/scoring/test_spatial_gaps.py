"""Free-gap summaries of edge strips: they decide most points, never differently from ray casting."""

import math

import numpy as np
import pytest
import shapely
import torch
from shapely.geometry import Polygon

from explorevla_rl.scoring import spatial_index as S

F64 = torch.float64

RINGS = [
    [[0, 0], [3, 0], [3, 3], [2, 3], [2, 1], [1, 1], [1, 3], [0, 3]],  # U: an outside gap between the prongs
    [[0, 0], [2, 0], [4, 0], [4, 2], [4, 4], [0, 4]],  # square with collinear vertices
    # a thin curved lane (an arc band) of many short edges, as the maps' non-convex lanes
    [[10 + 20 * math.cos(a), 20 * math.sin(a)] for a in np.linspace(0.1, 1.4, 30)]
    + [[10 + 23.5 * math.cos(a), 23.5 * math.sin(a)] for a in np.linspace(1.4, 0.1, 30)],
    [[0, 10], [6, 10], [6, 11], [1, 11], [1, 12], [6, 12], [6, 13], [0, 13]],  # C: horizontal edges
]


def _strips(rings, strips_per_edge=2.0):
    start = torch.cat([torch.tensor(r, dtype=F64) for r in rings])
    end = torch.cat([torch.tensor(r, dtype=F64).roll(-1, 0) for r in rings])
    polygon = torch.cat([torch.full((len(r),), q, dtype=torch.int64) for q, r in enumerate(rings)])
    return S.EdgeStrips.build(start, end, polygon, len(rings), strips_per_edge=strips_per_edge), start, end


def _probe(rings, g):
    pts = [torch.rand(3000, 2, generator=g, dtype=F64) * 36 - 3]
    for r in rings:
        a = torch.tensor(r, dtype=F64)
        b = a.roll(-1, 0)
        pts += [a, (a + b) / 2, a + (b - a) / 3, a + torch.tensor([1e-12, 0.0], dtype=F64)]
    return torch.cat(pts)


@pytest.mark.parametrize("strips_per_edge", [0.5, 2.0, 6.0])
def test_gap_decisions_equal_shapely_everywhere(strips_per_edge, monkeypatch):
    strips, _, _ = _strips(RINGS, strips_per_edge)
    pts = _probe(RINGS, torch.Generator().manual_seed(11))
    cast = []
    real = S._ray_cast
    monkeypatch.setattr(S, "_ray_cast", lambda *a: cast.append(a[1].numel()) or real(*a))
    for q, ring in enumerate(RINGS):
        poly = torch.full((len(pts),), q, dtype=torch.int64)
        ours = S.points_in_strips(strips, poly, pts[:, :1], pts[:, 1:])[:, 0]
        want = shapely.contains_xy(Polygon(ring), pts[:, 0].numpy(), pts[:, 1].numpy())
        assert ours.tolist() == want.tolist(), f"polygon {q}"
    # most random points are decided by the summaries, not ray cast
    assert sum(cast) < 0.5 * len(RINGS) * len(pts)


def test_u_shape_gap_between_prongs_is_not_inside():
    strips, _, _ = _strips(RINGS[:1], 2.0)
    gap_lo, gap_hi = strips.gap
    hull_lo, hull_hi = strips.hull
    # strips of the prongs' height: the inside gaps lie within a prong, never across x = 1.5
    upper = (strips.y0[0] + (torch.arange(int(strips.num_strips[0])) + 0.5) * strips.height[0]) > 1.0
    assert bool(((gap_hi[upper] <= 1.5) | (gap_lo[upper] >= 1.5)).all())
    assert bool((hull_lo <= 0.0).all()) and bool((hull_hi >= 3.0).all())
    px = torch.tensor([[1.5, 0.5, 2.5, 1.5]], dtype=F64)
    py = torch.tensor([[2.0, 2.0, 2.0, 0.5]], dtype=F64)
    assert S.points_in_strips(strips, torch.tensor([0]), px, py).tolist() == [[False, True, True, True]]


def test_points_outside_the_y_range_and_nan_are_outside():
    strips, _, _ = _strips(RINGS[1:2], 2.0)
    px = torch.tensor([[2.0, 2.0, 2.0, float("nan"), 2.0]], dtype=F64)
    py = torch.tensor([[-1e-9, 4.0 + 1e-9, 2.0, 2.0, float("nan")]], dtype=F64)
    assert S.points_in_strips(strips, torch.tensor([0]), px, py).tolist() == [
        [False, False, True, False, False]
    ]


def test_lazy_summaries_are_the_eager_ones_of_the_strips_used():
    start = torch.cat([torch.tensor(r, dtype=F64) for r in RINGS])
    end = torch.cat([torch.tensor(r, dtype=F64).roll(-1, 0) for r in RINGS])
    polygon = torch.cat([torch.full((len(r),), q, dtype=torch.int64) for q, r in enumerate(RINGS)])
    eager = S.EdgeStrips.build(start, end, polygon, len(RINGS))
    lazy = S.EdgeStrips.build(start, end, polygon, len(RINGS), summarise=False)
    assert lazy.hull is None and lazy.gap is None
    pts = _probe(RINGS, torch.Generator().manual_seed(3))
    poly = torch.full((len(pts),), 2, dtype=torch.int64)  # the curved lane: many strips, a few used
    sid = lazy.strip_of(poly, pts[:, 1:])
    used = lazy.summarised(sid)
    assert lazy.hull is None  # a new object: the lazy one is never changed (threads may share it)
    rows = torch.unique(sid)
    assert torch.equal(used.hull[:, rows], eager.hull[:, rows])
    assert torch.equal(used.gap[:, rows], eager.gap[:, rows])
    unused = torch.ones(eager.hull.shape[1], dtype=torch.bool)
    unused[rows] = False
    assert bool(unused.any()) and bool(torch.isinf(used.gap[:, unused]).all())  # no summary: nothing decided
    for q in range(len(RINGS)):
        poly = torch.full((len(pts),), q, dtype=torch.int64)
        args = (poly, pts[:, :1], pts[:, 1:])
        assert torch.equal(S.points_in_strips(lazy, *args), S.points_in_strips(eager, *args)), q

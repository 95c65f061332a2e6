"""The planner's pure math against hand-computed values and shapely."""

import math

import numpy as np
import pytest
import shapely
import torch

from explorevla_rl.planning import functional as F

F64 = torch.float64


def _path(points, headings=None):
    xy = torch.tensor(points, dtype=F64)
    h = torch.zeros(len(points), dtype=F64) if headings is None else torch.tensor(headings, dtype=F64)
    return F.make_path(torch.cat([xy, h[:, None]], -1), torch.ones(len(points), dtype=torch.bool))


def test_path_progress_keeps_duplicated_vertices_as_zero_length_steps():
    path = _path([[0, 0], [3, 4], [3, 4], [3, 10]])
    assert path.progress_m.tolist() == [0.0, 5.0, 5.0, 11.0]
    assert path.length_m.item() == 11.0


def test_path_padding_repeats_the_last_vertex():
    poses = torch.tensor([[0, 0, 0], [10, 0, 0], [99, 99, 1]], dtype=F64)
    path = F.make_path(poses, torch.tensor([True, True, False]))
    assert path.xy[2].tolist() == [10.0, 0.0]
    assert path.num_vertices.item() == 2 and path.length_m.item() == 10.0
    out = F.path_interpolate(path, torch.tensor([5.0, 50.0], dtype=F64))
    assert out.tolist() == [[5.0, 0.0, 0.0], [10.0, 0.0, 0.0]]


def test_interpolate_clips_and_unwraps_heading():
    # heading jumps across +-pi: the unwrapped interpolation goes the short way round
    path = _path([[0, 0], [10, 0]], headings=[math.pi - 0.1, -math.pi + 0.1])
    out = F.path_interpolate(path, torch.tensor([-3.0, 5.0, 20.0], dtype=F64))
    assert out[0, 0].item() == pytest.approx(1e-5)  # clipped to [1e-5, length]
    assert out[2, 0].item() == 10.0
    assert abs(out[1, 2].item()) == pytest.approx(math.pi)  # midway = pi, not 0


def test_interpolate_zero_length_bracket_gives_zero_not_nan():
    path = _path([[0, 0], [0, 0]])
    out = F.path_interpolate(path, torch.tensor([0.0], dtype=F64))
    assert torch.isfinite(out).all() and out.abs().sum() == 0.0


def test_project_matches_shapely_on_random_polylines():
    rng = np.random.default_rng(0)
    pts = np.cumsum(rng.normal(size=(30, 2)) * 3.0, axis=0) + 5000.0
    queries = pts.mean(0) + rng.normal(size=(50, 2)) * 20.0
    line = shapely.LineString(pts)
    expected = [line.project(shapely.Point(q)) for q in queries]
    path = _path(pts.tolist())
    got = F.path_project(path, torch.tensor(queries, dtype=F64))
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-8)


def test_offset_is_positive_to_the_left():
    poses = torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=F64)  # heading north: left is -x
    out = F.offset_poses(poses, torch.tensor([1.0, -1.0], dtype=F64))
    np.testing.assert_allclose(
        out[:, 0].numpy(), [[-1.0, 0.0, math.pi / 2], [1.0, 0.0, math.pi / 2]], atol=1e-12
    )


def test_idm_step_by_hand():
    # free road (lead at 100 m, rear length 2.588), v = 10, target 15
    v, target = 10.0, 15.0
    s_star = 1.0 + v * 1.5 + v * v / (2.0 * math.sqrt(1.5 * 3.0))
    gap = 100.0 - 0.0 - 2.588
    accel = 1.5 * (1.0 - (v / target) ** 10 - (s_star / gap) ** 2)
    s, v1 = F.idm_step(
        torch.tensor(0.0, dtype=F64),
        torch.tensor(v, dtype=F64),
        lead_s_m=torch.tensor(100.0, dtype=F64),
        lead_v_mps=torch.tensor(0.0, dtype=F64),
        lead_rear_m=torch.tensor(2.588, dtype=F64),
        target_mps=torch.tensor(target, dtype=F64),
        dt_s=0.1,
    )
    assert s.item() == pytest.approx(1.0)  # old speed x 0.1 s
    assert v1.item() == pytest.approx(v + 0.1 * accel, abs=1e-12)


def test_idm_gap_is_floored_and_deceleration_clipped():
    # the phantom lead at progress 0 behind the ego: gap = max(0 - 50 - 0, 1) = 1, braking at -b
    s, v = F.idm_step(
        torch.tensor(50.0, dtype=F64),
        torch.tensor(5.0, dtype=F64),
        lead_s_m=torch.tensor(0.0, dtype=F64),
        lead_v_mps=torch.tensor(0.0, dtype=F64),
        lead_rear_m=torch.tensor(0.0, dtype=F64),
        target_mps=torch.tensor(10.0, dtype=F64),
        dt_s=0.1,
    )
    assert s.item() == pytest.approx(50.5) and v.item() == pytest.approx(4.7)


def test_shared_record_fill_reads_the_last_earlier_write():
    is_set = torch.tensor([[False, True, False, True, False], [True, False, False, False, False]])
    value = torch.tensor([[9.0, 1.0, 9.0, 2.0, 9.0], [7.0, 9.0, 9.0, 9.0, 9.0]])
    assert F.shared_record_fill(is_set, value).tolist() == [
        [0.0, 1.0, 1.0, 2.0, 2.0],
        [7.0, 7.0, 7.0, 7.0, 7.0],
    ]
    assert F.shared_record_fill(is_set, value, shared=False).tolist() == [
        [0.0, 1.0, 0.0, 2.0, 0.0],
        [7.0, 0.0, 0.0, 0.0, 0.0],
    ]


def test_forecast_moves_backwards_when_velocity_points_backwards():
    c = torch.tensor([[0.0, 0.0], [0.0, 0.0]], dtype=F64)
    h = torch.tensor([0.0, 0.0], dtype=F64)
    v = torch.tensor([[2.0, 0.0], [-2.0, 0.0]], dtype=F64)
    out = F.forecast_centers(c, h, v, torch.tensor([0.0, 1.0], dtype=F64))
    np.testing.assert_allclose(out[:, 1].numpy(), [[2.0, 0.0], [-2.0, 0.0]], atol=1e-12)


def _random_polygon(rng, center, n):
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = rng.uniform(1.0, 4.0, n)
    return np.stack([center[0] + r * np.cos(ang), center[1] + r * np.sin(ang)], -1)


def test_polygon_distance_and_centroid_match_shapely():
    rng = np.random.default_rng(1)
    a_list, b_list, expected, centroids = [], [], [], []
    V = 7
    for _ in range(200):
        a = _random_polygon(rng, rng.uniform(-8, 8, 2) + 1000.0, V)
        b = _random_polygon(rng, rng.uniform(-8, 8, 2) + 1000.0, V)
        a_list.append(a)
        b_list.append(b)
        expected.append(shapely.Polygon(a).distance(shapely.Polygon(b)))
        c = shapely.Polygon(a).centroid
        centroids.append([c.x, c.y])
    a = torch.tensor(np.array(a_list), dtype=F64)
    b = torch.tensor(np.array(b_list), dtype=F64)
    n = torch.full((len(a),), V)
    got = F.polygon_distance(a, n, b, n)
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-9)
    assert (got == 0).sum() > 20 and (got > 0).sum() > 20  # both cases exercised
    np.testing.assert_allclose(F.polygon_centroid(a, n).numpy(), centroids, atol=1e-9)


def test_nested_polygons_are_at_distance_zero():
    big = torch.tensor([[[0, 0], [10, 0], [10, 10], [0, 10]]], dtype=F64)
    small = torch.tensor([[[4, 4], [5, 4], [5, 5], [4, 5]]], dtype=F64)
    four = torch.tensor([4])
    assert F.polygon_distance(big, four, small, four).item() == 0.0
    assert F.polygon_distance(small, four, big, four).item() == 0.0


def test_polyline_within_matches_shapely_buffer_distance():
    rng = np.random.default_rng(2)
    C, V = 12, 6
    lines, polys, expected = [], [], []
    for _ in range(200):
        line = np.cumsum(rng.normal(size=(C, 2)), 0) * 2.0
        poly = _random_polygon(rng, line.mean(0) + rng.normal(size=2) * 6.0, V)
        lines.append(line)
        polys.append(poly)
        expected.append(shapely.LineString(line).distance(shapely.Polygon(poly)) <= 1.1485)
    got = F.polyline_polygon_within(
        torch.tensor(np.array(lines), dtype=F64),
        torch.full((200,), C),
        torch.tensor(np.array(polys), dtype=F64),
        torch.full((200,), V),
        1.1485,
    )
    assert got.tolist() == expected
    assert 20 < sum(expected) < 180

import numpy as np
import pytest

from explorevla_rl.scenes.synthetic.geometry import (
    EGO_FRONT_M,
    EGO_REAR_M,
    Path,
    apply_se2,
    box_corners,
    boxes_overlap,
    ego_corners,
    integrate_curvature,
    poses_to_local,
    to_local,
)
from explorevla_rl.scenes.synthetic.roads import _connector_path


def test_quarter_circle_ends_where_geometry_says():
    r = 20.0
    p = integrate_curvature(np.zeros(3), lengths_m=[np.pi / 2 * r], curvatures=[(1 / r, 1 / r)], step_m=0.01)
    np.testing.assert_allclose(p.xy[-1], [r, r], atol=1e-4)
    assert p.heading[-1] == pytest.approx(np.pi / 2, abs=1e-9)
    assert p.length_m == pytest.approx(np.pi / 2 * r, rel=1e-6)
    np.testing.assert_allclose(p.curvature()[5:-5], 1 / r, rtol=1e-3)


def test_project_gives_arc_length_and_signed_offset():
    p = integrate_curvature(np.zeros(3), lengths_m=[50.0], curvatures=[(0.0, 0.0)]).resample(0.5)
    s, lat = p.project(np.array([[10.3, 1.5], [20.0, -2.0], [-3.0, 0.0]]))
    np.testing.assert_allclose(s, [10.3, 20.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(lat, [1.5, -2.0, 3.0], atol=1e-9)


def test_interp_extends_straight_beyond_the_end():
    p = Path.from_xy(np.array([[0.0, 0.0], [1.0, 0.0]]))
    xy, h = p.interp(np.array([3.0]))
    np.testing.assert_allclose(xy, [[3.0, 0.0]])
    assert h[0] == 0.0


def test_se2_round_trip():
    pose = np.array([100.0, -50.0, 2.5])
    pts = np.array([[1.0, 2.0], [-3.0, 0.5]])
    np.testing.assert_allclose(to_local(pose, apply_se2(pose, pts)), pts, atol=1e-12)
    rel = poses_to_local(pose, np.array([[*apply_se2(pose, np.array([2.0, 1.0])), 2.5 + 0.3]]))
    np.testing.assert_allclose(rel, [[2.0, 1.0, 0.3]], atol=1e-12)


def test_ego_corners_match_the_pacifica_footprint():
    c = ego_corners(np.array([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(c[:, 0].max(), EGO_FRONT_M, atol=1e-12)
    np.testing.assert_allclose(c[:, 0].min(), -EGO_REAR_M, atol=1e-12)
    np.testing.assert_allclose(np.abs(c[:, 1]), 2.297 / 2, atol=1e-12)


def test_boxes_overlap_separating_axis():
    a = box_corners(np.array([0.0, 0.0]), np.array(0.0), 4.0, 2.0)
    touching = box_corners(np.array([4.0, 0.0]), np.array(0.0), 4.0, 2.0)
    apart = box_corners(np.array([4.1, 0.0]), np.array(0.0), 4.0, 2.0)
    rotated = box_corners(np.array([2.9, 0.5]), np.array(np.pi / 4), 2.0, 2.0)  # corner pokes in
    diagonal_gap = box_corners(np.array([3.5, 2.5]), np.array(np.pi / 4), 2.0, 2.0)
    got = boxes_overlap(a[None], np.stack([touching, apart, rotated, diagonal_gap]))
    assert got.tolist() == [True, False, True, False]


@pytest.mark.parametrize("exit_pose", [(13.0, 13.0, np.pi / 2), (8.0, -8.0, -np.pi / 2),
                                       (20.0, 5.0, np.pi / 2), (30.0, 0.0, 0.0)])
def test_connector_reaches_its_exit_with_continuous_heading(exit_pose):
    exit_ = np.array(exit_pose)
    p = _connector_path(np.zeros(3), exit_)
    np.testing.assert_allclose(p.xy[-1], exit_[:2], atol=0.05)
    assert p.heading[-1] == pytest.approx(exit_[2], abs=1e-3)
    assert np.abs(np.diff(p.curvature())).max() < 0.01  # clothoids: no curvature jumps

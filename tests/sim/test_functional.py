"""The world's pure maths against hand-computed values."""

import math

import numpy as np
import pytest
import torch

from explorevla_rl.scenes.synthetic.geometry import integrate_curvature
from explorevla_rl.sim import functional as F
from explorevla_rl.sim.batch import FlatPaths


def test_path_interp_matches_the_synthetic_path_and_extends_straight():
    arc = integrate_curvature(
        np.array([3.0, -2.0, 0.4]), lengths_m=[20.0, 15.0], curvatures=[(0.0, 0.05), (0.05, 0.05)]
    )
    line = integrate_curvature(np.zeros(3), lengths_m=[10.0], curvatures=[(0.0, 0.0)])
    paths, (first, last, offset, length) = FlatPaths.build(
        [(line.xy, line.heading, line.s), (arc.xy, arc.heading, arc.s)]
    )
    s = np.array([0.0, 7.3, 19.99, 34.9, 35.0, 40.0, -2.0])
    xy, h = F.path_interp(
        paths.key, paths.xy, paths.heading, first[1:], last[1:], offset[1:], length[1:], torch.tensor(s)[None]
    )
    want_xy, want_h = arc.interp(s)
    np.testing.assert_allclose(xy[0].numpy(), want_xy, atol=1e-9)
    np.testing.assert_allclose(h[0].numpy(), want_h, atol=1e-12)


def test_idm_free_road_and_behind_a_standing_lead():
    v = torch.tensor([10.0, 10.0])
    a = F.idm_acceleration(
        v,
        torch.tensor([20.0, 10.0]),
        gap_m=torch.tensor([math.inf, 30.0]),
        closing_mps=torch.tensor([0.0, 10.0]),
    )
    # free: 1.5 (1 - (10/20)^4); lead: s* = 2.5 + 15 + 100 / (2 sqrt(3)) = 46.3675, a = 1.5 (0 - (s*/30)^2)
    s_star = 2.5 + 15.0 + 100.0 / (2 * math.sqrt(3.0))
    torch.testing.assert_close(a, torch.tensor([1.5 * (1 - 0.0625), -1.5 * (s_star / 30.0) ** 2]))
    torch.testing.assert_close(
        F.desired_gap(torch.tensor([10.0]), torch.tensor([10.0])), torch.tensor([s_star])
    )


def test_corridor_gaps_find_the_box_ahead_in_the_lane_only():
    along = torch.arange(0.0, 30.1, 2.5)  # samples ahead of the front bumper on the x axis
    sample_xy = torch.stack([along, torch.zeros_like(along)], -1)[None, None]  # [1, 1, S, 2]
    zeros = torch.zeros(1, 1, len(along))
    centers = torch.tensor(
        [[[12.0, 0.3], [8.0, 3.5], [-10.0, 0.0], [20.0, 0.0]]]
    )  # ahead, next lane, behind, ahead
    heading = torch.zeros(1, 4)
    half_l, half_w = torch.full((1, 4), 2.0), torch.full((1, 4), 1.0)
    speed = torch.tensor([[5.0, 9.0, 9.0, 1.0]])
    gap, speed_along, in_lane = F.corridor_gaps(
        sample_xy,
        zeros,
        along[None, None],
        torch.full((1, 1), 1.0),
        centers,
        heading,
        half_l,
        half_w,
        speed,
        torch.ones(1, 1, 4, dtype=torch.bool),
    )
    assert gap[0, 0, 0].item() == pytest.approx(10.0)  # 12 m minus its half length
    assert math.isinf(gap[0, 0, 1]) and math.isinf(gap[0, 0, 2])  # beside, behind: no lead
    assert in_lane[0, 0].tolist() == [True, False, True, True]
    lead_gap, lead_speed = F.nearest_lead(gap, speed_along)
    assert lead_gap.item() == pytest.approx(10.0) and lead_speed.item() == pytest.approx(5.0)


def test_scores_by_hand():
    ratio = F.progress_ratio(torch.tensor([50.0, 120.0, 1.0]), torch.tensor([100.0, 100.0, 3.0]))
    assert ratio.tolist() == [0.5, 1.0, 1.0]  # clipped; an expert that hardly moved counts as done
    slc = F.speed_limit_compliance(torch.tensor([2.23 * 10, 2.23 * 30]), torch.tensor([20, 20]))
    torch.testing.assert_close(slc, torch.tensor([0.5, 0.0]))
    parts = {
        "nc": torch.tensor([1.0, 0.5]),
        "dac": torch.tensor([1.0, 1.0]),
        "ddc": torch.tensor([1.0, 1.0]),
        "making_progress": torch.tensor([1.0, 1.0]),
        "ep": torch.tensor([0.5, 1.0]),
        "ttc": torch.tensor([1.0, 0.0]),
        "speed_limit": torch.tensor([1.0, 1.0]),
        "comfort": torch.tensor([0.0, 1.0]),
    }
    torch.testing.assert_close(
        F.closed_loop_score(parts), torch.tensor([(2.5 + 5 + 4) / 16, 0.5 * (5 + 4 + 2) / 16])
    )
    step = torch.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    hd = F.hd_score(
        step,
        torch.ones(2, 3),
        torch.tensor([[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]]),
        torch.ones(2, 3),
        torch.tensor([2, 3]),
        torch.tensor([0.5, 1.0]),
    )
    torch.testing.assert_close(hd, torch.tensor([0.5 * (1.0 + 2 / 7) / 2, 1.0]))

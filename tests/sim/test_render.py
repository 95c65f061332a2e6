"""The batched camera draws what the synthetic renderer draws."""

import numpy as np
import pytest
import torch

from explorevla_rl.scenes.synthetic import render as synthetic
from explorevla_rl.scenes.synthetic.world import generate_scene
from explorevla_rl.sim.render import ASPHALT, GRASS, GroundRaster, MarkingGrid, Renderer
from sim.factories import SEEDS, scenario


@pytest.mark.parametrize("road_type", ["curve", "merge"])
def test_frames_match_the_synthetic_renderer(road_type):
    sc = scenario(road_type)
    logged = generate_scene(seed=SEEDS[road_type], road_type=road_type, image_hw=(32, 56))
    renderer = Renderer([sc], image_hw=(32, 56))
    for k, frame in ((1, 0), (0, -5)):
        pose = torch.tensor(
            sc.agent_pose[:, 0]
            + frame * 0.1 * np.concatenate([sc.agent_velocity_mps[:, 0], np.zeros((sc.num_agents, 1))], -1)
        )[None]
        rgb, depth = renderer.render(
            torch.tensor([0]),
            torch.tensor(sc.ego_pose[[-1 - (1 - k)]]),
            pose,
            torch.tensor(sc.agent_present[:, 0])[None],
        )
        same = (rgb[0] == logged.camera_image[k]).all(0).float().mean()
        assert same > 0.98, same
        assert (depth[0] - logged.camera_depth_m[k]).abs().max() < 1e-3


def test_ground_raster_is_exact_away_from_edges():
    rng = np.random.default_rng(0)
    ring = np.array([[0.0, 0.0], [40.0, 3.0], [38.0, 30.0], [12.0, 22.0], [2.0, 35.0]])  # not convex
    raster = GroundRaster.build(road=[ring], carpark=[])
    pts = rng.uniform(-5.0, 45.0, size=(4000, 2))
    exact = synthetic._points_in_polygons(pts, [ring])[:, 0]
    got = raster.lookup(pts)
    a, b = ring, np.roll(ring, -1, axis=0)
    d = b - a
    t = np.clip(((pts[:, None] - a) * d).sum(-1) / (d * d).sum(-1), 0, 1)
    dist = np.linalg.norm(pts[:, None] - (a + t[..., None] * d), axis=-1).min(-1)
    far = dist > 0.15
    np.testing.assert_array_equal(got[far], np.where(exact[far], ASPHALT, GRASS))


def test_marking_grid_lists_every_piece_that_can_reach_a_point():
    rng = np.random.default_rng(1)
    lanes = [
        np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 3.5], [0.0, 3.5]]),
        np.array([[0.0, 3.5], [30.0, 3.5], [30.0, 7.0], [0.0, 7.0]]),
    ]
    grid = MarkingGrid.build(lanes, lanes)
    pts = rng.uniform(-1.0, 31.0, size=(3000, 2)) * np.array([1.0, 0.25])
    cell = np.floor((pts - grid.origin) / 2.0).astype(int)
    seg = grid.segments
    for p, (cx, cy) in zip(pts, cell):
        a, b = seg[:, 0], seg[:, 1]
        t = np.clip(((p - a) * (b - a)).sum(-1) / ((b - a) ** 2).sum(-1), 0, 1)
        near = set(np.nonzero(np.linalg.norm(p - (a + t[:, None] * (b - a)), axis=-1) < 0.7)[0].tolist())
        slot = grid.cell[cy, cx]
        listed = set(grid.slots[slot][grid.slots[slot] >= 0].tolist()) if slot >= 0 else set()
        assert near <= listed

import numpy as np
import pytest
import torch

from explorevla_rl import schema
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.scenes.synthetic import render
from explorevla_rl.scenes.synthetic.render import MAX_DEPTH_M, render_camera, render_future
from explorevla_rl.scenes.synthetic.world import generate_scene

from .factories import scene

HW = (64, 112)


def _scene_with_box(distance_m: float, *, road: bool = False) -> Scene:
    s = Scene.blank(num_agents=1, num_polygons=1 if road else 0, image_hw=HW)
    ego = torch.tensor([1000.0, -2000.0, 0.7], dtype=torch.float64)
    s.ego_pose[:] = ego
    f = torch.tensor([np.cos(0.7), np.sin(0.7)], dtype=torch.float64)
    left = torch.tensor([-np.sin(0.7), np.cos(0.7)], dtype=torch.float64)
    s.agent_pose[0, :, :2] = ego[:2] + distance_m * f
    s.agent_pose[0, :, 2] = 0.7
    s.agent_size_m[0] = torch.tensor([4.0, 2.0, 1.5], dtype=torch.float64)
    s.agent_present[0] = True
    s.agent_class[0] = int(schema.AgentClass.VEHICLE)
    if road:  # a 4 m wide road under the ego, 200 m long
        corners = [(-50.0, 2.0), (-50.0, -2.0), (150.0, -2.0), (150.0, 2.0)]
        s.polygon_xy[0] = torch.stack([ego[:2] + a * f + b * left for a, b in corners])
        s.polygon_layer[0] = int(schema.MapLayer.ROADBLOCK)
    return s


@pytest.mark.parametrize("distance_m", [12.0, 25.0, 40.0])
def test_a_box_ahead_appears_at_its_distance(distance_m):
    s = _scene_with_box(distance_m)
    rgb, depth = render_camera(s, s.ego_pose[-1], 0, image_hw=HW)
    face = distance_m - 2.0 - render.CAMERA_X_M  # front face of the box, camera z-depth
    row = HW[0] // 2 + 1  # just below the horizon: the ray hits the box, not the sky
    centre = depth[row, HW[1] // 2 - 1: HW[1] // 2 + 1]
    torch.testing.assert_close(centre, torch.full_like(centre, face), atol=1e-3, rtol=0)
    empty = Scene.blank(num_agents=0, image_hw=HW)
    empty.ego_pose[:] = s.ego_pose[-1]
    rgb0, depth0 = render_camera(empty, empty.ego_pose[-1], 0, image_hw=HW)
    assert depth0[row, HW[1] // 2] > face + 5.0
    assert not torch.equal(rgb[:, row, HW[1] // 2], rgb0[:, row, HW[1] // 2])


def test_ground_depth_grows_towards_the_horizon_and_the_sky_is_far():
    s = Scene.blank(num_agents=0, image_hw=HW)
    _, depth = render_camera(s, s.ego_pose[-1], 0, image_hw=HW)
    k = render.camera_intrinsics(HW)
    rows = torch.arange(HW[0] // 2, HW[0])
    expected = torch.tensor(k[1, 1] * render.CAMERA_Z_M / (rows.numpy() + 0.5 - k[1, 2]), dtype=torch.float32)
    torch.testing.assert_close(depth[HW[0] // 2:, 0], expected.clamp(max=MAX_DEPTH_M), rtol=1e-5, atol=1e-4)
    assert (torch.diff(depth[HW[0] // 2:, HW[1] // 2]) < 0).all()
    assert (depth[: HW[0] // 2] == MAX_DEPTH_M).all()


def test_road_polygons_are_drawn_as_asphalt():
    s = _scene_with_box(60.0, road=True)
    rgb, _ = render_camera(s, s.ego_pose[-1], 0, image_hw=HW)
    bottom_centre = rgb[:, -1, HW[1] // 2].float()
    asphalt = torch.tensor(render.ASPHALT, dtype=torch.float32)
    torch.testing.assert_close(bottom_centre, asphalt, atol=1, rtol=0)
    bottom_corner = rgb[:, -1, 0].float()  # 2.8 m to the side at the bottom row: off the road
    assert not torch.allclose(bottom_corner, torch.tensor(render.ASPHALT, dtype=torch.float32), atol=5)


@pytest.mark.parametrize("road_type", ["straight", "curve", "intersection", "merge"])
def test_stored_frames_are_what_the_renderer_draws(road_type):
    s = scene(2, road_type)
    rgb, depth = render_future(s, s.expert_poses)
    assert torch.equal(rgb, s.future_image[0]) and torch.equal(depth, s.future_depth_m[0])
    rgb_now, _ = render_camera(s, s.ego_pose[-1], 0, image_hw=tuple(s.camera_image.shape[-2:]))
    assert torch.equal(rgb_now, s.camera_image[-1])
    assert s.camera_image.dtype == torch.uint8 and s.camera_depth_m.dtype == torch.float32
    torch.testing.assert_close(s.camera_intrinsics, torch.tensor(render.camera_intrinsics((16, 28)),
                                                                 dtype=torch.float32))


def test_render_future_follows_the_given_trajectory():
    s = scene(2, "straight")
    stay = torch.zeros(8, 3, dtype=torch.float64)
    rgb_stay, depth_stay = render_future(s, stay)
    rgb_now, depth_now = render_camera(s, s.ego_pose[-1], 5, image_hw=(16, 28))
    assert torch.equal(rgb_stay, rgb_now) and torch.equal(depth_stay, depth_now)
    rgb_big, _ = render_future(s, s.expert_poses, image_hw=HW)
    assert rgb_big.shape == (3, *HW)


def test_render_future_rejects_a_bad_trajectory():
    with pytest.raises(ValueError, match=r"expected \(P, 3\)"):
        render_future(scene(2, "straight"), torch.zeros(8, 2))


def test_past_frames_stand_at_the_ego_history_and_extend_the_same_scene():
    s = scene(3, "intersection")
    longer = generate_scene(seed=3, road_type="intersection", image_hw=(16, 28), past_frames=3)
    assert longer.camera_image.shape == (4, 3, 16, 28) and longer.camera_depth_m.shape == (4, 16, 28)
    # the two latest frames, the future frame and everything else are those of the default scene
    assert torch.equal(longer.camera_image[-2:], s.camera_image)
    assert torch.equal(longer.future_image, s.future_image)
    assert torch.equal(longer.agent_pose, s.agent_pose) and torch.equal(longer.ego_pose, s.ego_pose)
    # the oldest frame is the camera at the ego's pose 1.5 s earlier, agents 15 frames back
    oldest, _ = render_camera(longer, longer.ego_pose[0], -15, image_hw=(16, 28))
    assert torch.equal(oldest, longer.camera_image[0])
    assert not torch.equal(longer.camera_image[0], longer.camera_image[-1])


@pytest.mark.parametrize("past_frames", [-1, 4, 1.0, True])
def test_past_frames_beyond_the_ego_history_are_refused(past_frames):
    with pytest.raises(ValueError, match=r"past_frames must be an int from 0 to 3 .*1.5 s"):
        generate_scene(seed=0, road_type="straight", image_hw=(16, 28), past_frames=past_frames)


def test_no_past_frame_leaves_the_current_one_alone():
    s = generate_scene(seed=1, road_type="curve", image_hw=(16, 28), past_frames=0)
    assert s.camera_image.shape[0] == 1 and torch.equal(s.camera_image[0], scene(1, "curve").camera_image[-1])

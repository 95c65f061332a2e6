import math

import pytest
import torch

from explorevla_rl.scenes.synthetic.render import camera_intrinsics, render_future
from explorevla_rl.scenes.synthetic.render import camera_rays as render_rays
from explorevla_rl.scenes.synthetic.world import generate_scene
from explorevla_rl.world_model.warp import SYNTHETIC_CAMERA, camera_rays, ground_plane_warp

HW = (32, 56)
HFOV_DEG, FORWARD_M, HEIGHT_M = SYNTHETIC_CAMERA


def _focal() -> float:
    return float(camera_intrinsics(HW)[0, 0])


def _row_ramp() -> torch.Tensor:
    """An image whose value is the row coordinate of the pixel centre (bilinear sampling reads it back)."""
    h, w = HW
    return (torch.arange(h, dtype=torch.float32) + 0.5)[None, None, :, None].expand(1, 1, h, w).clone()


def _column_ramp() -> torch.Tensor:
    h, w = HW
    return (torch.arange(w, dtype=torch.float32) + 0.5)[None, None, None, :].expand(1, 1, h, w).clone()


def test_the_rays_are_the_renderers_camera():
    ours = camera_rays(HW, HFOV_DEG)
    theirs = torch.from_numpy(render_rays(HW)).float()
    assert torch.allclose(ours, theirs / theirs[:, :1], atol=1e-6)


def test_standing_still_gives_the_frame_back():
    image = torch.rand(2, 3, *HW)
    warped, valid = ground_plane_warp(image, torch.zeros(2, 3), camera=SYNTHETIC_CAMERA)
    assert bool(valid.all()) and torch.allclose(warped, image, atol=1e-5)


def test_driving_forward_moves_each_ground_row_to_the_row_of_its_nearer_point():
    # centre column, row v below the horizon: the ground at distance z_t = f * height / (v - h/2) ahead
    # of the camera; d metres forward it is z_t + d ahead of the current camera, at row
    # h/2 + f * height / (z_t + d)
    h, w = HW
    f, d = _focal(), 4.0
    warped, valid = ground_plane_warp(_row_ramp(), torch.tensor([[d, 0.0, 0.0]]), camera=SYNTHETIC_CAMERA)
    col = w // 2  # pixel centre w/2 + 0.5: nearly the optical axis
    for row in (h // 2 + 3, h // 2 + 8, h - 1):
        v = row + 0.5
        right = (col + 0.5 - w / 2) / f
        z_t = f * HEIGHT_M / (v - h / 2)  # along the optical axis
        x_t, y_t = z_t, -right * z_t  # the ground point, relative to the target camera
        depth_src = x_t + d
        expected = h / 2 + f * HEIGHT_M / depth_src
        assert bool(valid[0, row, col])
        assert float(warped[0, 0, row, col]) == pytest.approx(expected, abs=1e-3), (row, y_t)
    # the rows above the horizon are the sky at infinity: driving forward leaves them where they were
    assert torch.allclose(warped[0, 0, : h // 2 - 1], _row_ramp()[0, 0, : h // 2 - 1], atol=1e-4)


def test_turning_left_shifts_the_sky_by_the_tangent_and_opens_the_left_edge():
    h, w = HW
    f, heading = _focal(), 0.2
    warped, valid = ground_plane_warp(_column_ramp(), torch.tensor([[0.0, 0.0, heading]]),
                                      camera=SYNTHETIC_CAMERA)
    row, col = 2, w // 2  # sky, centre column: its ray turned by the heading
    right = (col + 0.5 - w / 2) / f
    angle = heading - math.atan(right)  # left of the current optical axis
    assert float(warped[0, 0, row, col]) == pytest.approx(w / 2 - f * math.tan(angle), abs=1e-3)
    # just above the horizon (on the ground the camera's move counts too; at the top the corner turns out)
    sky = valid[0, h // 2 - 1]
    # a column at angle b left of the axis shows the source's b + heading: blank where that is past the edge
    blank = round(w / 2 - f * math.tan(math.radians(HFOV_DEG) / 2 - heading))
    assert not bool(sky[: blank - 1].any()) and bool(sky[blank + 1 :].all())
    assert bool((warped[0, 0][~valid[0]] == 0).all()) and not bool(valid[0, :, 0].any())


def _drive(x_m: float, y_m: float, heading_rad: float) -> torch.Tensor:
    """A trajectory [8, 3] whose every pose, the one at the future frame's time included, is this one."""
    return torch.tensor([x_m, y_m, heading_rad], dtype=torch.float64).expand(8, 3).clone()


@pytest.mark.parametrize("seed", [4, 5, 6])
@pytest.mark.parametrize("pose", [(4.0, 0.0, 0.0), (0.0, 1.0, 0.0), (5.0, -0.8, 0.05)])
def test_the_warp_of_a_render_is_near_the_render_from_the_new_pose(seed, pose):
    # the road, its markings and the grass lie on the ground plane: the warp moves them where the renderer
    # draws them from the new pose (agents left out: they stand above the ground). Compared in 4 x 4 blocks
    # of valid ground pixels: thin markings alias, one pixel wide, in either render
    hw = (64, 112)
    scene = generate_scene(seed=seed, road_type="straight", image_hw=hw)
    here, _ = render_future(scene, _drive(0.0, 0.0, 0.0), image_hw=hw, draw_agents=False)
    there, _ = render_future(scene, _drive(*pose), image_hw=hw, draw_agents=False)
    warped, valid = ground_plane_warp(here[None], _drive(*pose)[:1].float(), camera=SYNTHETIC_CAMERA)
    keep = valid.clone()
    keep[:, : hw[0] // 2 + 1] = False  # below the horizon
    blocks = torch.nn.functional.avg_pool2d(keep[None].float(), 4)[0, 0] == 1  # [16, 28]

    def pooled(image: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.avg_pool2d(image.float()[None], 4)[0][:, blocks]

    err_warp = (pooled(warped[0]) - pooled(there)).abs().mean()
    err_copy = (pooled(here) - pooled(there)).abs().mean()
    assert float(err_warp) < 0.6 * float(err_copy)


def test_uint8_frames_come_back_as_float_in_their_range():
    image = torch.full((1, 3, *HW), 200, dtype=torch.uint8)
    warped, valid = ground_plane_warp(image, torch.tensor([[3.0, 0.5, 0.1]]), camera=SYNTHETIC_CAMERA)
    assert warped.dtype == torch.float32
    assert torch.allclose(warped[0][:, valid[0]], torch.tensor(200.0), atol=1e-3)


@pytest.mark.parametrize(
    ("image", "pose", "camera", "match"),
    [
        (torch.zeros(3, *HW), torch.zeros(1, 3), SYNTHETIC_CAMERA, r"image \[N, C, H, W\] and pose \[N, 3\]"),
        (torch.zeros(2, 3, *HW), torch.zeros(1, 3), SYNTHETIC_CAMERA, r"got \(2, 3, 32, 56\) and \(1, 3\)"),
        (torch.zeros(1, 3, *HW), torch.zeros(1, 3), (190.0, 1.6, 1.6), r"hfov_deg in \(0, 180\)"),
        (torch.zeros(1, 3, *HW), torch.zeros(1, 3), (60.0, 1.6, 0.0), r"height_m > 0"),
    ],
)
def test_bad_inputs_are_named(image, pose, camera, match):
    with pytest.raises(ValueError, match=match):
        ground_plane_warp(image, pose, camera=camera)

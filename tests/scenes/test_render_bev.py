import pytest
import torch

from explorevla_rl.scenes.render_bev import render_bev
from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scenes.synthetic.world import generate_scene


def test_render_bev_writes_a_picture_with_extra_trajectories(tmp_path):
    scene = generate_scene(seed=5, road_type="intersection", image_hw=(16, 28))
    swerve = scene.expert_poses.clone()
    swerve[:, 1] += 3.0
    out = render_bev(scene, tmp_path / "sub" / "bev.png", trajectories={"swerve": swerve})
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image

    assert Image.open(out).size[0] > 1000


def test_render_bev_refuses_a_batch(tmp_path):
    scene = generate_scene(seed=5, road_type="straight", image_hw=(8, 14))
    with pytest.raises(ValueError, match="takes one scene"):
        render_bev(stack_scenes([scene, scene]), tmp_path / "x.png")
    assert torch.is_tensor(scene.camera_image)

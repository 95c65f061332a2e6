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


def _figure_of(monkeypatch, tmp_path, scene, **kwargs):
    """Render and keep the figure (render_bev closes it) to read what was drawn."""
    from explorevla_rl.scenes import render_bev as module

    kept = []
    monkeypatch.setattr(module.plt, "close", kept.append)
    module.render_bev(scene, tmp_path / "bev.png", **kwargs)
    return kept[0]


def test_the_lateral_axis_reads_y_with_the_left_on_the_left(monkeypatch, tmp_path):
    scene = generate_scene(seed=5, road_type="straight", image_hw=(16, 28))
    left = scene.expert_poses.clone()
    left[:, 1] = 2.0  # 2 m to the car's left
    fig = _figure_of(monkeypatch, tmp_path, scene, trajectories={"left": left})
    ax = fig.axes[0]
    low, high = ax.get_xlim()
    assert low > 0 > high  # inverted: positive y (left) on the left of the picture
    line = next(line for line in ax.get_lines() if line.get_label() == "left")
    assert list(line.get_xdata()[1:]) == [2.0] * 8  # drawn at its own y, not at -y
    assert "left +" in ax.get_xlabel()


def test_compared_plans_are_drawn_in_distinct_styles_with_the_agents_future(monkeypatch, tmp_path):
    scene = generate_scene(seed=5, road_type="intersection", image_hw=(16, 28))
    fig = _figure_of(monkeypatch, tmp_path, scene, trajectories={"stage 1": scene.expert_poses,
                                                                 "stage 2": scene.expert_poses})
    ax = fig.axes[0]
    lines = {line.get_label(): line for line in ax.get_lines()}
    one, two = lines["stage 1"], lines["stage 2"]
    assert (one.get_linestyle(), one.get_marker()) != (two.get_linestyle(), two.get_marker())
    assert one.get_linewidth() > two.get_linewidth()  # the first underneath, wider: both stay visible
    labels = [text.get_text() for text in ax.get_legend().get_texts()]
    assert {"agents at t0", "agents at +1 s", "agents at +2 s", "agents at +4 s"} <= set(labels)
    depth_bar = fig.axes[-1]
    assert max(depth_bar.get_yticks()) <= float(scene.camera_depth_m[-1].max()) + 1e-6

import pytest
import torch

from explorevla_rl.eval import plots
from explorevla_rl.scenes.scene import Scene, stack_scenes


def _line(scale):
    return torch.stack([scale * torch.arange(1, 9.0), torch.zeros(8), torch.zeros(8)], -1)


def test_comparison_writes_one_png_per_scene(tmp_path, monkeypatch):
    monkeypatch.setattr(plots, "_render_bev", lambda: None)  # the matplotlib path
    scenes = stack_scenes([Scene.blank(num_polygons=1, token=f"s/{i}") for i in range(2)])
    trajectories = {"stage 1": torch.stack([_line(1.0)] * 2), "stage 2": torch.stack([_line(2.0)] * 2)}
    paths = plots.plot_comparison(scenes, trajectories, tmp_path)
    assert [p.name for p in paths] == ["bev_000_s_0.png", "bev_001_s_1.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in paths)


def test_comparison_uses_render_bev_when_available(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(plots, "_render_bev", lambda: lambda scene, path, trajectories: calls.append(
        (scene.token, sorted(trajectories), tuple(trajectories["a"].shape))))
    scenes = stack_scenes([Scene.blank(token="x")])
    plots.plot_comparison(scenes, {"a": _line(1.0)[None], "b": _line(1.0)[None]}, tmp_path, version=None)
    assert calls == [("x", ["a", "b"], (8, 3))]


def test_wrong_trajectory_shape_is_reported(tmp_path):
    scenes = stack_scenes([Scene.blank(token="x"), Scene.blank(token="y")])
    with pytest.raises(ValueError, match=r"trajectories\['a'\] has shape \(1, 8, 3\), expected \(2, P, 3\)"):
        plots.plot_comparison(scenes, {"a": _line(1.0)[None]}, tmp_path)


def test_each_trajectory_is_labelled_with_its_pdms_and_failing_sub_scores(tmp_path, monkeypatch):
    from explorevla_rl.scenes.synthetic import generate_scene
    from explorevla_rl.scoring import PDMScorer

    calls = []
    monkeypatch.setattr(plots, "_render_bev", lambda: lambda scene, path, trajectories: calls.append(
        list(trajectories)))
    scenes = stack_scenes([generate_scene(seed=3, road_type="straight", image_hw=(8, 14))])
    off_road = scenes.expert_poses.clone()
    off_road[..., 1] += torch.linspace(2, 30, 8, dtype=torch.float64)  # leaves the road to the left
    plots.plot_comparison(scenes, {"stage 1": scenes.expert_poses, "stage 2": off_road}, tmp_path)
    expected = PDMScorer("v1")(scenes, torch.stack([scenes.expert_poses, off_road], 1))[0]
    first, second = calls[0]
    assert first.startswith(f"stage 1: PDMS {100 * float(expected['score'][0]):.1f}")
    assert second.startswith("stage 2: PDMS 0.0, fails ") and "DAC" in second


def test_score_label_names_what_failed():
    scores = {"nc": 0.5, "dac": 1.0, "ttc": 0.0, "comfort": 1.0, "ep": 0.875, "score": 0.25}
    assert plots.score_label("a", scores) == "a: PDMS 25.0, fails NC 0.5, TTC (EP 88)"
    v2 = {"nc": 1.0, "dac": 1.0, "ddc": 1.0, "tlc": 0.0, "ep": 1.0, "ttc": 1.0, "lk": 1.0, "hc": 1.0,
          "ec": float("nan"), "score": 0.0}
    assert plots.score_label("b", v2, version="v2") == "b: EPDMS 0.0, fails TLC (EP 100)"


def test_the_matplotlib_view_points_the_ego_where_it_drives(tmp_path, monkeypatch):
    import math

    import matplotlib.pyplot as plt

    kept = []
    monkeypatch.setattr(plt, "close", kept.append)
    scene = Scene.blank(num_polygons=1)
    scene.ego_pose[:, 2] = -math.pi / 2  # driving south
    plots.plot_bev_matplotlib(scene, tmp_path / "bev.png", trajectories={"a": _line(1.0)})
    ax = kept[0].axes[0]
    arrow = next(child for child in ax.get_children() if type(child).__name__ == "Annotation")
    (tip_x, tip_y), (x0, y0) = arrow.xy, arrow.xyann
    assert tip_y < y0 - 5 and abs(tip_x - x0) < 1e-6  # the arrow points south
    line = next(line for line in ax.get_lines() if line.get_label() == "a")
    assert max(line.get_ydata()) <= 1e-9  # and so does the trajectory in the global frame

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
    plots.plot_comparison(scenes, {"a": _line(1.0)[None], "b": _line(1.0)[None]}, tmp_path)
    assert calls == [("x", ["a", "b"], (8, 3))]


def test_wrong_trajectory_shape_is_reported(tmp_path):
    scenes = stack_scenes([Scene.blank(token="x"), Scene.blank(token="y")])
    with pytest.raises(ValueError, match=r"trajectories\['a'\] has shape \(1, 8, 3\), expected \(2, P, 3\)"):
        plots.plot_comparison(scenes, {"a": _line(1.0)[None]}, tmp_path)

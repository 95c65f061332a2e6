import json

import pytest
import torch

from explorevla_rl.world_model.analysis import bonus_table, format_table, plot_future_samples, straight_scenes
from explorevla_rl.world_model.counterfactuals import counterfactual_trajectories, render_counterfactuals
from explorevla_rl.world_model.normalizer import EntropyNormalizer

from .conftest import tiny_arrays


def test_bonus_table_fields_and_l2(tiny_model, tmp_path):
    arrays = tiny_arrays(6)
    norm = EntropyNormalizer()
    norm.calibrate(torch.tensor([0.0]), torch.tensor([10.0]))
    gain_norm = EntropyNormalizer(signal="entropy_gain")
    gain_norm.calibrate(torch.tensor([0.0]), torch.tensor([1.0]))
    res = bonus_table(
        tiny_model,
        norm,
        arrays,
        gain_normalizer=gain_norm,
        signal="entropy_gain",
        samples_per_scene=3,
        plot=tmp_path / "scatter.png",
    )
    assert res["num_scenes"] == 3  # the straight ones
    for kind in ("speed", "direction"):
        assert {"l2_mean", "l2_std", "bonus_mean", "bonus_std", "entropy_mean", "entropy_gain_std"} <= set(
            res[kind]
        )
        assert 0.0 <= res[kind]["bonus_mean"] <= 1.0 and res[kind]["l2_mean"] > 0
        assert res[kind]["bonus_mean"] == res[kind]["gain_bonus_mean"]
    assert res["expert"]["l2_mean"] == 0.0
    with pytest.raises(ValueError, match="needs gain_normalizer"):
        bonus_table(tiny_model, norm, arrays, signal="entropy_gain")
    assert (tmp_path / "scatter.png").stat().st_size > 1000
    json.dumps(res)  # serializable for --json
    assert "| speed change |" in format_table(res)


def test_straight_scene_filter_error():
    with pytest.raises(ValueError, match="no 'roundabout' scenes"):
        straight_scenes(tiny_arrays(2), scene_type="roundabout")


def test_future_samples_picture(tiny_model, tmp_path):
    out = plot_future_samples(tiny_model, tiny_arrays(2), tmp_path / "fig.png", num_rows=2, steps=2)
    assert out.stat().st_size > 1000


def test_counterfactuals_keep_the_path_and_render():
    expert = torch.stack([torch.arange(1, 9.0) * 4, torch.zeros(8), torch.zeros(8)], -1)[None].repeat(2, 1, 1)
    cf = counterfactual_trajectories(
        expert, per_scene=4, speed_range=(0.5, 1.5), generator=torch.Generator().manual_seed(0)
    )
    assert cf.shape == (2, 4, 8, 3) and torch.allclose(cf[..., 1], torch.zeros(2, 4, 8))
    ratio = cf[..., 0, 0] / 4.0
    assert (ratio >= 0.5 - 1e-6).all() and (ratio <= 1.5 + 1e-6).all()

    def fake_render(scene, traj):
        return torch.full((3, 4, 4), int(traj[0, 0]), dtype=torch.uint8), torch.full(
            (4, 4), float(traj[0, 0])
        )

    rgb, depth = render_counterfactuals(["a", "b"], cf, render_fn=fake_render)
    assert rgb.shape == (2, 4, 3, 4, 4) and depth.shape == (2, 4, 4, 4)
    assert torch.allclose(depth[:, :, 0, 0], cf[..., 0, 0])
    with pytest.raises(ValueError, match="3 scenes but trajectories for 2"):
        render_counterfactuals(["a", "b", "c"], cf, render_fn=fake_render)

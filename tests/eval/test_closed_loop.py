"""Closed-loop evaluation and the ``closed-loop`` command."""

import json

import pytest

from explorevla_rl.cli import main
from explorevla_rl.eval.closed_loop import evaluate_closed_loop
from explorevla_rl.scenes.synthetic.generate import generate_dataset
from explorevla_rl.sim.builder import build_scenario


def test_expert_beats_constant_velocity_and_every_score_is_reported():
    scenarios = [build_scenario(seed=s, road_type="curve", duration_s=3.0) for s in (31, 32)]
    expert = evaluate_closed_loop("expert", scenarios, image_hw=None)
    straight = evaluate_closed_loop("constant_velocity", scenarios, image_hw=None)
    assert expert["num_scenes"] == 2 and len(expert["per_scene"]) == 2
    assert expert["cls"] > straight["cls"]
    for key in ("cls", "route_completion", "hd_score", "collision_rate", "offroad_rate", "scene_steps_per_s"):
        assert key in expert
    assert {r["token"] for r in expert["per_scene"]} == {sc.token for sc in scenarios}


def test_unknown_policy_is_named():
    with pytest.raises(FileNotFoundError, match="neither one of"):
        evaluate_closed_loop(
            "fast_driver", [build_scenario(seed=1, road_type="merge", duration_s=1.0)], image_hw=None
        )


def test_command_writes_the_summary_and_an_animation(tmp_path, capsys):
    scenes = generate_dataset(tmp_path / "scenes", num_scenes=4, seed=3, test_fraction=0.5, image_hw=(8, 14))
    out, gif = tmp_path / "cl.json", tmp_path / "episode.gif"
    code = main(
        [
            "closed-loop",
            "--scenes",
            str(scenes),
            "--policy",
            "constant_velocity",
            "--reactive",
            "--json",
            str(out),
            "--render",
            str(gif),
            "--duration-s",
            "1.0",
            "--batch-size",
            "2",
        ]
    )
    assert code == 0 and gif.stat().st_size > 0
    summary = json.loads(out.read_text())
    for key in (
        "num_scenes",
        "cls_nr",
        "cls_r",
        "route_completion",
        "collision_rate",
        "offroad_rate",
        "scene_steps_per_s",
    ):
        assert summary[key] is not None, key
    assert summary["num_scenes"] == 2 and len(summary["reactive"]["per_scene"]) == 2
    assert '"cls_nr"' in capsys.readouterr().out

"""examples/grpo_minimal.py (your own actor in a plain GRPO loop) and the examples' command lines."""

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    from explorevla_rl.scenes.synthetic import generate_dataset

    return generate_dataset(tmp_path_factory.mktemp("minimal") / "scenes", num_scenes=6, seed=0,
                            test_fraction=0.34, image_hw=(16, 16), progress=False)


def test_the_minimal_loop_trains_its_own_actor_on_a_few_scenes(scenes, capsys):
    example = _load("grpo_minimal")
    actor = example.make_actor()
    assert len(actor.module) == 2 and callable(actor.get_dist)  # a ProbabilisticActor: params, then dist
    out = example.main(["--scenes", str(scenes), "--steps", "3", "--scenes-per-step", "2", "--group-size",
                        "4", "--eval-scenes", "2", "--learning-rate", "1e-2"])
    text = capsys.readouterr().out
    assert "step   3  reward" in text and "test PDMS of the mean trajectory" in text
    assert 0.0 <= out["pdms_before"] <= 1.0 and 0.0 <= out["pdms_after"] <= 1.0


@pytest.mark.parametrize("script, expected", [
    ("ablate_rewards", ("Reward ablations", "--seeds", "--skip-delta-sweep", "--gain-row", "--steps")),
    ("ablate_generation", ("Table 4", "--seeds", "--rows", "--tokenizer-preset")),
    ("grpo_minimal", ("in one plain loop", "--group-size", "--kl-coef")),
    ("grpo_navsim", ("post-train a stage-1 driving policy", "--model-size")),
])
def test_example_help_describes_the_script(script, expected, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(EXAMPLES))  # as `python examples/<script>.py` has it
    with pytest.raises(SystemExit) as exit_info:
        _load(script).parse_args(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for text in expected:
        assert text in out, text

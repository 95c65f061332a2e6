import contextlib

import pytest
import torch
from tensordict import TensorDict

from explorevla_rl import schema
from explorevla_rl.rewards.bonus import ExplorationBonus
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.entropy import token_entropy
from explorevla_rl.world_model.model import UnifiedModel
from explorevla_rl.world_model.normalizer import EntropyNormalizer

B, G = 2, 3


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    cfg = ModelConfig(tokenizer=TokenizerConfig(image_hw=(16, 16), codebook_size=16), dim=16, num_layers=1,
                      num_heads=2)
    return UnifiedModel(cfg)


@pytest.fixture
def normalizer():
    norm = EntropyNormalizer()
    norm.calibrate(torch.tensor([2.0]), torch.tensor([2.9]))
    return norm


def step_td(grouped=True):
    gen = torch.Generator().manual_seed(1)
    image = torch.randint(0, 256, (B, 2, 3, 16, 16), generator=gen, dtype=torch.uint8)
    state = torch.randn(B, schema.STATE_DIM, generator=gen)
    command = torch.tensor([0, 2])
    traj = torch.randn(B * G, schema.NUM_POSES, 3, generator=gen) * 3
    td = TensorDict({schema.IMAGE_KEY: image.repeat_interleave(G, 0),
                     schema.STATE_KEY: state.repeat_interleave(G, 0),
                     schema.COMMAND_KEY: command.repeat_interleave(G), schema.ACTION_KEY: traj},
                    batch_size=[B * G])
    if grouped:
        td.set(schema.GROUP_ID_KEY, torch.arange(B).repeat_interleave(G))
    return td


class Counting:
    def __init__(self):
        self.shapes = []

    def __call__(self, model, image, state, command, trajectories):
        self.shapes.append(tuple(trajectories.shape))
        return token_entropy(model, image, state, command, trajectories)


def test_one_batched_call_and_values_match_the_world_model(model, normalizer):
    td = step_td()
    counting = Counting()
    out = ExplorationBonus(model, normalizer, entropy_fn=counting).evaluate(td, None)
    assert counting.shapes == [(B, G, schema.NUM_POSES, 3)]
    expected_h = token_entropy(model, td[schema.IMAGE_KEY][::G], td[schema.STATE_KEY][::G],
                               td[schema.COMMAND_KEY][::G], td[schema.ACTION_KEY].view(B, G, -1, 3))
    torch.testing.assert_close(out["entropy"], expected_h.flatten())
    torch.testing.assert_close(out["bonus"], normalizer(expected_h).flatten())
    assert out["bonus"].dtype == torch.float32 and ((out["bonus"] >= 0) & (out["bonus"] <= 1)).all()
    # scoring each scene alone gives the same numbers
    for k in range(B):
        rows = slice(k * G, (k + 1) * G)
        alone = token_entropy(model, td[schema.IMAGE_KEY][rows][:1], td[schema.STATE_KEY][rows][:1],
                              td[schema.COMMAND_KEY][rows][:1], td[schema.ACTION_KEY][rows][None])
        torch.testing.assert_close(out["entropy"][rows], alone.flatten(), rtol=1e-4, atol=1e-5)


def test_ungrouped_rows_fall_back_to_one_candidate_per_scene(model, normalizer):
    counting = Counting()
    grouped = ExplorationBonus(model, normalizer).evaluate(step_td(), None)
    flat = ExplorationBonus(model, normalizer, entropy_fn=counting).evaluate(step_td(grouped=False), None)
    assert counting.shapes == [(B * G, 1, schema.NUM_POSES, 3)]
    torch.testing.assert_close(flat["entropy"], grouped["entropy"], rtol=1e-4, atol=1e-5)


def test_non_finite_rows_get_zero_and_leave_others_alone(model, normalizer):
    td = step_td()
    clean = ExplorationBonus(model, normalizer).evaluate(td.clone(), None)
    td[schema.ACTION_KEY][1, 2, 0] = float("nan")
    out = ExplorationBonus(model, normalizer).evaluate(td, None)
    assert out["bonus"][1] == 0 and out["entropy"][1] == 0
    keep = torch.arange(B * G) != 1
    torch.testing.assert_close(out["entropy"][keep], clean["entropy"][keep])


def test_context_wraps_the_call_and_bad_shapes_are_named(model, normalizer):
    entered = []

    @contextlib.contextmanager
    def ctx():
        entered.append(True)
        yield

    ExplorationBonus(model, normalizer, context=ctx)(step_td(), None)
    assert entered == [True]
    wrong = ExplorationBonus(model, normalizer, entropy_fn=lambda m, i, s, c, t: t[..., 0, 0].flatten())
    with pytest.raises(ValueError, match=r"expected \(2, 3\)"):
        wrong(step_td(), None)


def test_entropy_gain_signal_is_the_entropy_above_the_models_own_plan(model, normalizer):
    from explorevla_rl.world_model.entropy import entropy_gain

    td = step_td()
    gain_norm = EntropyNormalizer(signal="entropy_gain")
    gain_norm.calibrate(torch.tensor([-0.1]), torch.tensor([0.2]))
    out = ExplorationBonus(model, gain_norm, signal="entropy_gain").evaluate(td, None)
    expected = entropy_gain(model, td[schema.IMAGE_KEY][::G], td[schema.STATE_KEY][::G],
                            td[schema.COMMAND_KEY][::G], td[schema.ACTION_KEY].view(B, G, -1, 3))
    torch.testing.assert_close(out["entropy"], expected.flatten())
    torch.testing.assert_close(out["bonus"], gain_norm(expected).flatten())
    plain = ExplorationBonus(model, normalizer).evaluate(td, None)  # default: the plain token entropy
    assert plain["entropy"].min() > 0 and not torch.allclose(plain["entropy"], out["entropy"])
    with pytest.raises(ValueError, match="calibrated on 'entropy_gain'"):
        ExplorationBonus(model, gain_norm)
    with pytest.raises(ValueError, match="signal must be one of"):
        ExplorationBonus(model, normalizer, signal="gain")

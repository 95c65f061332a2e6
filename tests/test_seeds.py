import pytest

from explorevla_rl.eval.evaluate import sampling_seed
from explorevla_rl.seeds import SEED_STRIDE, offset_seed
from explorevla_rl.training.seeding import step_seed


def test_offset_seed_hand_computed():
    assert SEED_STRIDE == 1_000_003
    assert offset_seed(0, 0) == 0 and offset_seed(0, 9) == 9
    assert offset_seed(2, 5) == 2_000_011
    assert offset_seed(2**61, 1) == (2**61 * 1_000_003 + 1) % 2**62  # wraps below 2**62
    assert 0 <= offset_seed(-1, 0) < 2**62  # a valid generator seed for any int


@pytest.mark.parametrize("seed", [0, 1, 2, 7, 123_456])
def test_derived_seeds_are_the_formulas_the_runs_were_made_with(seed):
    for step in (0, 1, 2, 500):
        assert step_seed(seed, step) == (seed * 1_000_003 + step * 7_919) % 2**62
    for first_scene in (0, 16, 4_095):
        assert sampling_seed(seed, first_scene) == (seed * 1_000_003 + first_scene) % 2**62
    for offset in (0, 3, 999):  # a stage-1 step, a collector worker: the stride without a wrap
        assert offset_seed(seed, offset) == seed * 1_000_003 + offset

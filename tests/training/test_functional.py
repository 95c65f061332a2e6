import itertools

import pytest
import torch

from explorevla_rl.training import functional as F


def test_group_center_handles_unsorted_and_uneven_groups():
    gid = torch.tensor([7, 3, 7, 3, 3])
    v = torch.tensor([1.0, 2.0, 3.0, 4.0, 6.0])  # group means 2 (id 7) and 4 (id 3)
    assert F.group_center(v, gid).tolist() == [-1.0, -2.0, 1.0, 0.0, 2.0]


def test_bonus_share_limits_and_scale_invariance():
    gid = torch.tensor([0, 0, 1, 1])
    q = torch.tensor([0.2, 0.8, 0.1, 0.9])
    constant = torch.full((4,), 0.3)
    assert float(F.bonus_share(q, constant, gid)) == 0.0  # bonus constant in every group
    assert float(F.bonus_share(constant, q, gid)) == 1.0  # quality constant in every group
    assert float(F.bonus_share(constant, constant, gid)) == 0.0  # no signal
    b = torch.tensor([0.1, 0.0, 0.0, 0.3])
    # hand-computed: |Q~| sums to 0.6 + 0.8 = 1.4, |B~| to 0.1 + 0.3 = 0.4
    assert float(F.bonus_share(q, b, gid)) == pytest.approx(0.4 / 1.8)
    assert float(F.bonus_share(3 * q, 3 * b, gid)) == pytest.approx(0.4 / 1.8)


def test_zero_variance_fraction_counts_groups():
    gid = torch.tensor([0, 0, 1, 1, 2, 2])
    r = torch.tensor([0.5, 0.5, 0.1, 0.9, 1.0, 1.0])
    assert float(F.zero_variance_fraction(r, gid)) == pytest.approx(2 / 3)
    # the loss's definition: exactly equal rewards only (a 1e-12 spread is a spread)
    assert float(F.zero_variance_fraction(r + torch.tensor([0, 1e-12, 0, 0, 0, 0]).double(), gid)) == 1 / 3


def test_shape_errors():
    with pytest.raises(ValueError, match=r"values \(2, 1\) and group_id \(2,\) must both be \[N\]"):
        F.group_center(torch.zeros(2, 1), torch.zeros(2, dtype=torch.long))


def test_the_cosine_schedule_runs_from_the_base_rate_to_a_tenth_and_constant_stays():
    rates = [F.scheduled_learning_rate("cosine", 0.02, s, 9) for s in range(1, 10)]
    assert rates[0] == pytest.approx(0.02) and rates[-1] == pytest.approx(0.02 * F.COSINE_FINAL_FRACTION)
    assert rates[4] == pytest.approx(0.02 * (F.COSINE_FINAL_FRACTION + 1) / 2)  # half way: the mean
    assert all(a > b for a, b in itertools.pairwise(rates))  # strictly falling
    assert F.scheduled_learning_rate("cosine", 0.02, 1, 1) == pytest.approx(0.02)  # one step: the base rate
    assert {F.scheduled_learning_rate("constant", 0.02, s, 9) for s in range(1, 10)} == {0.02}
    with pytest.raises(ValueError, match="unknown learning-rate schedule 'linear'"):
        F.scheduled_learning_rate("linear", 0.02, 1, 9)
    with pytest.raises(ValueError, match=r"step 10 is outside the run's steps 1..9"):
        F.scheduled_learning_rate("cosine", 0.02, 10, 9)

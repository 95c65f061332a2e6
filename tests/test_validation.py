"""The one number check (configs, flags, losses): finite, in range, refused by name."""

import argparse
import math
import re

import pytest

from explorevla_rl.validation import check_number, finite_float, range_text


@pytest.mark.parametrize(
    ("bounds", "good", "bad"),
    [
        (dict(ge=0.0), [0.0, 3, 1e300], [-1e-12, math.nan, math.inf, -math.inf]),
        (dict(gt=0.0, lt=1.0), [0.5, 1e-9], [0.0, 1.0, math.nan]),
        (dict(ge=-20.0, le=2.0), [-20.0, 2.0], [2.0000001, -math.inf]),
        ({}, [-5.0, 7], [math.nan, math.inf]),
    ],
)
def test_good_values_pass_as_floats_and_bad_ones_are_refused_by_name(bounds, good, bad):
    for value in good:
        assert check_number("x", value, **bounds) == float(value)
    for value in bad:
        with pytest.raises(ValueError, match=rf"^x must {re.escape(range_text(**bounds))} .*got {value!r}"):
            check_number("x", value, **bounds)


@pytest.mark.parametrize("value", [True, "0.1", None, [0.1]])
def test_non_numbers_are_refused(value):
    shown = re.escape(repr(value))
    with pytest.raises(ValueError, match=rf"x must be a number that can be >= 0, got {shown}"):
        check_number("x", value, ge=0)


def test_none_only_when_optional_and_the_hint_is_kept():
    assert check_number("x", None, gt=0, optional=True) is None
    with pytest.raises(ValueError, match=r"x must be > 0 \(a finite number\), got -1; try 0.1$"):
        check_number("x", -1, gt=0, hint="try 0.1")


@pytest.mark.parametrize(("text", "problem"), [("nan", "is not a finite number"), ("-inf", "is not a finite "
                                                                                             "number"),
                                               ("ten", "is not a number")])
def test_finite_float_flags(text, problem):
    assert finite_float("-2.5e-3") == -2.5e-3
    with pytest.raises(argparse.ArgumentTypeError, match=rf"'{text}' {problem}"):
        finite_float(text)


def test_the_clip_range_is_one_rule_for_the_config_and_the_loss():
    import torch

    from explorevla_rl.losses import GRPOLoss
    from explorevla_rl.policies import make_trajectory_actor
    from explorevla_rl.training.config import small_cpu

    class Planner(torch.nn.Module):
        def plan(self, image, state, command):
            return torch.zeros(state.shape[0], 8, 3), torch.zeros(state.shape[0], 8, 3)

    actor = make_trajectory_actor(Planner())
    for bad in (0.0, 1.0, float("nan")):
        with pytest.raises(ValueError, match=r"clip_epsilon must be in \(0, 1\)"):
            small_cpu(clip_epsilon=bad)
        with pytest.raises(ValueError, match=r"clip_epsilon must be in \(0, 1\)"):
            GRPOLoss(actor, clip_epsilon=bad, kl_coef=0.0)
    with pytest.raises(ValueError, match=r"clip_epsilon_high must be in \(0, 1\)"):
        GRPOLoss(actor, clip_epsilon=0.1, clip_epsilon_high=1.5, kl_coef=0.0)

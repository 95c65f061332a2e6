import math

import pytest
import torch

from explorevla_rl.eval.gap_share import gap_share


def _scenes(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    base = 0.6 + 0.3 * torch.rand(n, generator=g, dtype=torch.float64)
    oracle = base + 0.1 * torch.rand(n, generator=g, dtype=torch.float64)
    return base, oracle


def test_share_is_the_ratio_of_mean_gains_hand_computed():
    base = torch.tensor([0.5, 0.7, 0.9])
    oracle = torch.tensor([0.8, 0.9, 1.0])  # gap (0.3 + 0.2 + 0.1) / 3
    new = torch.tensor([0.6, 0.8, 0.8])  # gain (0.1 + 0.1 - 0.1) / 3
    out = gap_share(new, base, oracle, resamples=100)
    assert out["share"] == pytest.approx(0.1 / 0.6)
    assert out["gap"] == pytest.approx(0.6 / 3)
    assert out["num_scenes"] == 3
    assert out["low"] <= out["share"] <= out["high"]


def test_a_resample_without_a_gap_leaves_no_interval():
    base = torch.tensor([0.5, 0.7, 0.9])
    oracle = torch.tensor([0.8, 0.9, 0.9])  # the third scene alone, drawn three times, has no gap
    with pytest.warns(RuntimeWarning, match="cannot be calculated"):
        out = gap_share(torch.tensor([0.6, 0.8, 0.8]), base, oracle, resamples=200)
    assert out["share"] == pytest.approx(0.1 / 0.5)
    assert math.isnan(out["low"]) and math.isnan(out["high"])


def test_several_seeds_give_the_mean_of_their_shares():
    base, oracle = _scenes(50)
    gap = oracle - base
    seeds = torch.stack([base + 0.25 * gap, base + 0.75 * gap])  # shares 0.25 and 0.75
    out = gap_share(seeds, base, oracle, resamples=200)
    assert out["share"] == pytest.approx(0.5)
    # each seed a fixed fraction of every scene's gap: every resample gives 0.5 exactly
    assert out["low"] == pytest.approx(0.5) and out["high"] == pytest.approx(0.5)


def test_interval_holds_the_estimate_narrows_with_more_scenes_and_is_reproducible():
    base, oracle = _scenes(100)
    g = torch.Generator().manual_seed(1)
    new = base + (oracle - base) * torch.rand(100, generator=g, dtype=torch.float64) * 1.2
    small = gap_share(new, base, oracle, resamples=500, seed=3)
    assert small["low"] < small["share"] < small["high"]
    assert gap_share(new, base, oracle, resamples=500, seed=3) == small
    many = gap_share(new.repeat(16), base.repeat(16), oracle.repeat(16), resamples=500, seed=3)
    assert many["share"] == pytest.approx(small["share"])
    # 16x the scenes: about a quarter of the width
    ratio = (many["high"] - many["low"]) / (small["high"] - small["low"])
    assert 0.15 < ratio < 0.4


def test_no_gap_gives_nan():
    base = torch.tensor([0.8, 0.9, 0.7])
    out = gap_share(base + 0.05, base, base, resamples=10)
    assert math.isnan(out["share"]) and math.isnan(out["low"]) and math.isnan(out["high"])
    assert out["gap"] == 0.0


@pytest.mark.parametrize(
    ("new", "base", "oracle", "kwargs", "match"),
    [
        (torch.zeros(3), torch.zeros(3), torch.zeros(4), {}, r"base and oracle as \[N\].*\(3,\) and \(4,\)"),
        (torch.zeros(4), torch.zeros(3), torch.zeros(3), {}, r"new as \[N\] or \[S, N\] with N = 3.*\(4,\)"),
        (torch.zeros(2, 2, 3), torch.zeros(3), torch.zeros(3), {}, r"new as \[N\] or \[S, N\]"),
        (torch.zeros(3), torch.zeros(3), torch.zeros(3), {"confidence": 1.0}, r"confidence must lie in"),
        (torch.zeros(3), torch.zeros(3), torch.zeros(3), {"resamples": 0}, r"resamples must be >= 1"),
    ],
)
def test_bad_input_names_what_is_wrong(new, base, oracle, kwargs, match):
    with pytest.raises(ValueError, match=match):
        gap_share(new, base, oracle, **kwargs)

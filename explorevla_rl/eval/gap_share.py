"""How much of the gap between a baseline and an oracle a policy closes, with an interval over scenes.

A stage-2 policy is read against two rows of the same test scenes: stage 1's mean plan (the baseline) and
stage 1's best of N (an oracle that keeps, per scene, the sample the scorer likes best).
The share of the gap is ``mean(new - base) / mean(oracle - base)``: 0 is stage 1, 1 is the oracle. It is
a ratio of two means over the same scenes, so its uncertainty comes from which scenes were drawn; the
interval resamples scenes (all rows of a scene together, a paired bootstrap, `scipy.stats.bootstrap`).

Example:
    >>> import torch
    >>> from explorevla_rl.eval.gap_share import gap_share
    >>> base = torch.tensor([0.8, 0.6, 0.9, 0.7])
    >>> oracle = torch.tensor([1.0, 0.8, 1.0, 0.9])   # gap 0.175
    >>> new = torch.tensor([0.9, 0.7, 0.95, 0.8])     # gains 0.0875
    >>> out = gap_share(new, base, oracle, resamples=200)
    >>> round(out["share"], 3), out["low"] <= out["share"] <= out["high"], out["num_scenes"]
    (0.5, True, 4)
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy import stats

__all__ = ["gap_share"]


def gap_share(new: torch.Tensor, base: torch.Tensor, oracle: torch.Tensor, *, confidence: float = 0.95,
              resamples: int = 2000, seed: int = 0) -> dict[str, float | int]:
    """The share of the ``base -> oracle`` gap that ``new`` closes, and its bootstrap interval over scenes.

    ``new`` is one policy's per-scene scores, or several seeds' (``[S, N]``): then the share is the mean of
    the seeds' shares, and each resample draws the same scenes for every seed. ``low`` and ``high`` bound
    the central ``confidence`` interval (percentile bootstrap, ``resamples`` draws of the N scenes with
    replacement, generator seeded by ``seed``). Where the gap is not positive (the oracle is no better
    than the baseline) the share is undefined and every value is NaN.

    Shapes:
        new [N] or [S, N], base [N], oracle [N] (per-scene scores of the same scenes, same order)
        -> {"share", "low", "high", "gap", "num_scenes"}
    """
    if base.dim() != 1 or base.numel() < 2 or oracle.shape != base.shape:
        raise ValueError(f"gap_share needs base and oracle as [N] per-scene scores of the same N >= 2 "
                         f"scenes, got {tuple(base.shape)} and {tuple(oracle.shape)}")
    rows = new[None] if new.dim() == 1 else new  # [S, N]
    if rows.dim() != 2 or rows.shape[1] != base.shape[0] or rows.shape[0] == 0:
        raise ValueError(f"gap_share needs new as [N] or [S, N] with N = {base.shape[0]} (the scenes of "
                         f"base), got {tuple(new.shape)}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"gap_share confidence must lie in (0, 1), got {confidence}")
    if resamples < 1:
        raise ValueError(f"gap_share resamples must be >= 1, got {resamples}")
    base_np = base.double().cpu().numpy()
    oracle_np = oracle.double().cpu().numpy()
    rows_np = rows.double().cpu().numpy()  # [S, N]
    gap = float((oracle_np - base_np).mean())
    if not gap > 0.0:
        nan = float("nan")
        return {"share": nan, "low": nan, "high": nan, "gap": gap, "num_scenes": int(base.numel())}

    def share(base_s: np.ndarray, oracle_s: np.ndarray, *policies: np.ndarray, axis: int = -1) -> np.ndarray:
        """Mean over the policies of mean(new - base) / mean(oracle - base); arrays [..., N] -> [...]."""
        gap_s = (oracle_s - base_s).mean(axis=axis)
        gap_s = np.where(gap_s > 0.0, gap_s, np.nan)  # a resample with no gap has no share
        return np.mean([(p - base_s).mean(axis=axis) / gap_s for p in policies], axis=0)

    estimate = float(share(base_np, oracle_np, *rows_np))
    result = stats.bootstrap((base_np, oracle_np, *rows_np), share, paired=True, vectorized=True,
                             n_resamples=resamples, confidence_level=confidence, method="percentile",
                             rng=np.random.default_rng(seed))
    low, high = (float(v) for v in (result.confidence_interval.low, result.confidence_interval.high))
    if not (math.isfinite(low) and math.isfinite(high)):  # some resample had no gap (a handful of scenes)
        low, high = float("nan"), float("nan")
    return {"share": estimate, "low": low, "high": high, "gap": gap, "num_scenes": int(base.numel())}

"""Pure maths of training: the diagnostics and the learning-rate schedule (no state, no TorchRL).

Example:
    >>> import torch
    >>> from explorevla_rl.training.functional import group_center, bonus_share
    >>> gid = torch.tensor([0, 0, 1, 1])
    >>> group_center(torch.tensor([1.0, 3.0, 5.0, 5.0]), gid).tolist()
    [-1.0, 1.0, 0.0, 0.0]
    >>> quality = torch.tensor([0.9, 1.0, 0.5, 0.5]); bonus = torch.tensor([0.0, 0.2, 0.3, 0.1])
    >>> round(float(bonus_share(quality, bonus, gid)), 4)
    0.8
"""

from __future__ import annotations

import math

import torch

from explorevla_rl.losses.functional import group_advantages


def group_center(values: torch.Tensor, group_id: torch.Tensor) -> torch.Tensor:
    """``values`` minus their group mean: the numerator of the group-relative advantage, computed by
    `explorevla_rl.losses.functional.group_advantages` itself (``scale="none"``), so the diagnostics and
    the loss share one definition (a group whose values are all equal is exactly 0).

    Shapes:
        values [N], group_id int64 [N] -> [N]
    """
    if values.shape != group_id.shape or values.ndim != 1:
        raise ValueError(f"values {tuple(values.shape)} and group_id {tuple(group_id.shape)} must both "
                         "be [N]")
    return group_advantages(values, group_id, scale="none").advantage


def bonus_share(quality: torch.Tensor, bonus: torch.Tensor, group_id: torch.Tensor) -> torch.Tensor:
    """How much of the advantage signal comes from the (gated, weighted) bonus, in [0, 1].

    With the reward R = Q + B split into its quality part Q (PDMS) and bonus part B, and ~ the
    within-group centring, share = sum |B~| / (sum |Q~| + sum |B~|). Group std scaling divides both parts
    alike, so the share is the same for every advantage scaling. 0 when the bonus is constant within
    every group; 1 when the quality is. 0 when both are (no signal at all).

    Shapes:
        quality [N], bonus [N], group_id [N] -> []
    """
    q = group_center(quality.double(), group_id).abs().sum()
    b = group_center(bonus.double(), group_id).abs().sum()
    total = q + b
    return torch.where(total > 0, b / total.clamp_min(torch.finfo(total.dtype).tiny), total.new_zeros(()))


def zero_variance_fraction(reward: torch.Tensor, group_id: torch.Tensor) -> torch.Tensor:
    """Fraction of groups whose rewards are all exactly equal: the groups the loss gives zero advantage
    (`explorevla_rl.losses.functional.group_advantages`'s own count, so the logged number is the loss's).

    Shapes:
        reward [N], group_id [N] -> []
    """
    out = group_advantages(reward.double(), group_id, scale="none")
    if int(out.num_groups) == 0:
        return reward.new_zeros((), dtype=torch.float64)
    return out.num_zero_variance_groups.double() / out.num_groups.double()


def r_squared(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The coefficient of determination of each column: 1 - mean squared error / variance of the target
    (1: exact; 0: no better than the target's mean; negative: worse). A column whose target is constant
    gives NaN.

    Shapes: predicted, target [N, F] -> [F]

    Example:
        >>> r_squared(torch.tensor([[1.0], [2.0], [4.0]]), torch.tensor([[1.0], [3.0], [5.0]])).tolist()
        [0.75]
    """
    if predicted.shape != target.shape or predicted.ndim != 2:
        raise ValueError(f"predicted {tuple(predicted.shape)} and target {tuple(target.shape)} must both be "
                         "[N, F]")
    predicted, target = predicted.double(), target.double()
    variance = target.var(0, unbiased=False)  # [F]
    error = (predicted - target).square().mean(0)  # [F]
    return torch.where(variance > 0, 1 - error / variance.clamp_min(torch.finfo(variance.dtype).tiny),
                       variance.new_full(variance.shape, math.nan))


#: where the cosine schedule ends, as a fraction of the base learning rate
COSINE_FINAL_FRACTION = 0.1


def scheduled_learning_rate(schedule: str, base_lr: float, step: int, steps: int) -> float:
    """The learning rate of update ``step`` (1-based) of ``steps``.

    ``"constant"``: ``base_lr`` throughout. ``"cosine"``: half a cosine from ``base_lr`` at step 1 down to
    `COSINE_FINAL_FRACTION` x ``base_lr`` at the last step. A constant rate keeps Adam stepping by about
    the same amount once the gradient is mostly noise, so a long run wanders off what it found; the
    decay lets it settle. A function of the step alone, so a resumed run continues the same schedule.

    Example:
        >>> [round(scheduled_learning_rate("cosine", 1.0, s, 5), 3) for s in range(1, 6)]
        [1.0, 0.868, 0.55, 0.232, 0.1]
        >>> scheduled_learning_rate("constant", 0.01, 7, 10)
        0.01
    """
    if schedule == "constant":
        return base_lr
    if schedule != "cosine":
        raise ValueError(f"unknown learning-rate schedule {schedule!r}; choose 'constant' or 'cosine'")
    if not 1 <= step <= steps:
        raise ValueError(f"step {step} is outside the run's steps 1..{steps}")
    progress = (step - 1) / max(steps - 1, 1)  # 0 at the first update, 1 at the last
    decay = 0.5 * (1 + math.cos(math.pi * progress))  # 1 -> 0
    return base_lr * (COSINE_FINAL_FRACTION + (1 - COSINE_FINAL_FRACTION) * decay)

"""Pure maths of the continuous GRPO objective: no modules, no state, no TensorDicts.

Every function takes plain tensors whose leading dimensions are rows (one row = one sampled
trajectory, ``N = B * G``) and returns tensors of the same leading shape, so the stateful modules
(`explorevla_rl.losses.GRPOLoss`, `explorevla_rl.losses.GroupRelativeAdvantage`) only compose them.

Example:
    >>> import torch
    >>> from explorevla_rl.losses import functional as F
    >>> rewards = torch.tensor([1.0, 0.0, 0.5, 0.5])
    >>> group_ids = torch.tensor([0, 0, 1, 1])
    >>> out = F.group_advantages(rewards, group_ids, scale="none")
    >>> out.advantage
    tensor([ 0.5000, -0.5000,  0.0000,  0.0000])
    >>> int(out.num_zero_variance_groups), int(out.num_groups)
    (1, 2)
    >>> F.k3_kl(torch.tensor([0.0]), torch.tensor([0.0]))
    tensor([0.])
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch

from explorevla_rl.choices import ADVANTAGE_SCALES, KL_ESTIMATORS

AdvantageScale = Literal["group", "batch", "none"]

#: largest log-difference fed to ``exp`` in the surrogate and the k3 term (``e^20 ~ 4.9e8``); beyond it the
#: surrogate's unclipped ratio stops growing and k3 continues linearly, so neither overflows float32
#: (``exp`` overflows past ~88) when a sharp Gaussian's log-prob moves by tens of nats
MAX_LOG_DIFF = 20.0

__all__ = [
    "ADVANTAGE_SCALES",
    "KL_ESTIMATORS",
    "MAX_LOG_DIFF",
    "GroupAdvantages",
    "clipped_surrogate",
    "effective_sample_size",
    "gaussian_kl",
    "group_advantages",
    "k1_kl",
    "k2_kl",
    "k3_kl",
    "kl_estimate",
    "log_ratio",
]



def log_ratio(new_log_prob: torch.Tensor, old_log_prob: torch.Tensor) -> torch.Tensor:
    """Log importance weight ``log(pi_new / pi_old) = new - old``; the old log-prob is detached.

    Shapes:
        new_log_prob [*R], old_log_prob [*R] -> [*R]
    """
    return new_log_prob - old_log_prob.detach()


def clipped_surrogate(log_weight: torch.Tensor, advantage: torch.Tensor, *, eps_low: float,
                      eps_high: float) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO's clipped surrogate gain ``min(r * A, clip(r, 1 - eps_low, 1 + eps_high) * A)`` per row.

    The clip is applied in log space (``log1p(-eps_low) <= log r <= log1p(eps_high)``), which is the
    same interval as TorchRL's ``ClipPPOLoss`` and avoids overflowing ``exp`` before the clamp.
    ``clipped`` is True where the ratio lies outside the trust region (TorchRL's ``clip_fraction``
    definition), whether or not the ``min`` selected the clipped term. The unclipped ratio is
    ``exp(min(log r, MAX_LOG_DIFF))``: identical below ``MAX_LOG_DIFF`` nats, and finite (with a zero
    gradient, as a dual clip) above it, where ``exp`` would otherwise overflow to ``inf * A`` and NaN
    gradients.

    Shapes:
        log_weight [*R], advantage [*R] -> (gain [*R], clipped bool [*R])
    """
    if not 0.0 <= eps_low < 1.0:
        raise ValueError(f"eps_low must be in [0, 1), got {eps_low}: the lower bound 1 - eps_low must be > 0")
    if eps_high < 0.0:
        raise ValueError(f"eps_high must be >= 0, got {eps_high}")
    low, high = math.log1p(-eps_low), math.log1p(eps_high)
    clamped = log_weight.clamp(low, high)
    ratio = log_weight.clamp(max=MAX_LOG_DIFF).exp()
    gain = torch.minimum(ratio * advantage, clamped.exp() * advantage)
    return gain, clamped != log_weight


def k1_kl(ref_log_prob: torch.Tensor, log_prob: torch.Tensor) -> torch.Tensor:
    """Schulman's k1 estimator of ``KL(pi || pi_ref)`` from samples of ``pi``: ``new - ref``.

    Unbiased for the value but of high variance and often negative; as a loss its expected gradient is
    ``E_pi[grad log pi] = 0`` on-policy, so it does not pull the policy towards the reference: log it,
    do not optimise it.

    Shapes:
        ref_log_prob [*R], log_prob [*R] -> [*R]
    """
    return log_prob - ref_log_prob


def k2_kl(ref_log_prob: torch.Tensor, log_prob: torch.Tensor) -> torch.Tensor:
    """Schulman's k2 estimator ``(new - ref)^2 / 2`` (biased, non-negative, low variance).

    As a loss on samples of ``pi`` its gradient ``E_pi[(log pi - log pi_ref) grad log pi]`` is exactly the
    gradient of ``KL(pi || pi_ref)`` on-policy: the penalty that matches the KL in the objective.

    Shapes:
        ref_log_prob [*R], log_prob [*R] -> [*R]
    """
    return 0.5 * (log_prob - ref_log_prob).pow(2)


def k3_kl(ref_log_prob: torch.Tensor, log_prob: torch.Tensor) -> torch.Tensor:
    """Schulman's k3 estimator of ``KL(pi || pi_ref)`` from samples of ``pi``.

    Unbiased and non-negative for the value; as a loss, though, its gradient on samples of ``pi`` is
    ``E_pi[(1 - pi_ref / pi) grad log pi] = -E_ref[grad log pi]``, the gradient of the *reverse*
    ``KL(pi_ref || pi)`` (GRPO's usual choice; use `k2_kl` for the forward KL's gradient).

    ``exp(ref - new) - (ref - new) - 1`` (computed with ``expm1``): non-negative, zero when equal.
    Where ``d = ref - new`` exceeds ``MAX_LOG_DIFF`` (``K``) the exponential is continued by its tangent,
    ``e^K (1 + d - K) - d - 1``: exact up to ``K``, then finite with a finite gradient ``e^K - 1`` that
    still pulls the policy back towards the reference (a plain clamp of ``d`` would flip its sign).

    Shapes:
        ref_log_prob [*R], log_prob [*R] -> [*R]
    """
    diff = ref_log_prob - log_prob
    excess = (diff - MAX_LOG_DIFF).clamp_min(0.0)  # zero (with a zero gradient) below the cap
    return torch.expm1(diff.clamp(max=MAX_LOG_DIFF)) + math.exp(MAX_LOG_DIFF) * excess - diff


def kl_estimate(estimator: str, ref_log_prob: torch.Tensor, log_prob: torch.Tensor) -> torch.Tensor:
    """The sample-based estimate named ``estimator`` (``"k1"``, ``"k2"`` or ``"k3"``) per row.

    Shapes:
        ref_log_prob [*R], log_prob [*R] -> [*R]
    """
    functions = {"k1": k1_kl, "k2": k2_kl, "k3": k3_kl}
    if estimator not in functions:
        raise ValueError(f"sample-based KL estimator must be one of {sorted(functions)}, got {estimator!r}")
    return functions[estimator](ref_log_prob, log_prob)


def gaussian_kl(loc_p: torch.Tensor, scale_p: torch.Tensor, loc_q: torch.Tensor, scale_q: torch.Tensor,
                *, event_dims: int = 2) -> torch.Tensor:
    """Analytic ``KL(p || q)`` of two diagonal Gaussians, summed over the last ``event_dims`` axes.

    Per coordinate: ``log(s_q / s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2``.

    Shapes:
        loc_p, scale_p, loc_q, scale_q [*R, *E] (E = the event axes, [P, 3] for trajectories) -> [*R]
    """
    if event_dims < 0 or event_dims > loc_p.ndim:
        raise ValueError(f"event_dims must be in [0, {loc_p.ndim}] for tensors of shape "
                         f"{tuple(loc_p.shape)}, got {event_dims}")
    var_ratio = (scale_p / scale_q).pow(2)
    mahalanobis = ((loc_p - loc_q) / scale_q).pow(2)
    per_coord = 0.5 * (var_ratio + mahalanobis - 1.0 - var_ratio.log())
    if event_dims == 0:
        return per_coord
    return per_coord.sum(dim=tuple(range(-event_dims, 0)))


def effective_sample_size(log_weight: torch.Tensor) -> torch.Tensor:
    """Normalised effective sample size ``(sum w)^2 / (n * sum w^2)`` of importance weights, in (0, 1].

    Computed in log space over all elements: ``exp(2 lse(lw) - lse(2 lw)) / n`` (as TorchRL's PPO
    ``ESS``, flattened first so that any batch shape gives the same number).

    Shapes:
        log_weight [*R] -> scalar
    """
    flat = log_weight.reshape(-1)  # [R]
    if flat.numel() == 0:
        raise ValueError("effective_sample_size needs at least one log-weight, got an empty tensor")
    log_ess = 2.0 * torch.logsumexp(flat, 0) - torch.logsumexp(2.0 * flat, 0)
    return log_ess.exp() / flat.numel()


class GroupAdvantages(NamedTuple):
    """Result of `group_advantages`.

    Shapes:
        advantage [N], zero_variance bool [N] (row belongs to a group whose rewards are all equal),
        num_zero_variance_groups int64 scalar, num_groups int64 scalar

    Example:
        >>> import torch
        >>> out = group_advantages(torch.tensor([1.0, 1.0, 0.0, 2.0]), torch.tensor([0, 0, 1, 1]))
        >>> out.zero_variance.tolist(), int(out.num_zero_variance_groups)
        ([True, True, False, False], 1)
    """

    advantage: torch.Tensor
    zero_variance: torch.Tensor
    num_zero_variance_groups: torch.Tensor
    num_groups: torch.Tensor


def group_advantages(rewards: torch.Tensor, group_ids: torch.Tensor, *, scale: AdvantageScale = "group",
                     eps: float = 1e-6) -> GroupAdvantages:
    """Group-relative advantages ``A_i = (R_i - mean_g R) / s``, vectorised over groups.

    ``s`` is chosen by ``scale``:

    - ``"group"``: the standard deviation of the row's group plus ``eps`` (GRPO);
    - ``"batch"``: the standard deviation of all rewards in the batch plus ``eps``;
    - ``"none"``: 1 (Dr. GRPO: no std scaling).

    Standard deviations are unbiased (Bessel-corrected), as ``torch.std`` and TorchRL's
    ``MCAdvantage``. Groups whose rewards are all exactly equal (including groups of one row) get an
    advantage of exactly 0 under every scale, and are counted. Group ids need not be contiguous
    or sorted. All group statistics come from one ``torch.unique`` and scatter-adds (no Python loop).

    Shapes:
        rewards [N] (or [N, 1]), group_ids int [N] -> `GroupAdvantages` (advantage [N], ...)
    """
    if scale not in ADVANTAGE_SCALES:
        raise ValueError(f"scale must be one of {ADVANTAGE_SCALES}, got {scale!r}")
    if group_ids.ndim != 1:
        raise ValueError(f"group_ids must have shape (N,), got {tuple(group_ids.shape)}")
    if rewards.shape == (*group_ids.shape, 1):
        rewards = rewards.squeeze(-1)  # [N, 1] -> [N]
    if rewards.shape != group_ids.shape:
        raise ValueError(f"rewards has shape {tuple(rewards.shape)}, expected (N,) or (N, 1) with "
                         f"N = {group_ids.shape[0]} rows as group_ids")
    if group_ids.dtype.is_floating_point or group_ids.dtype == torch.bool:
        raise ValueError(f"group_ids must be an integer tensor, got {group_ids.dtype}")
    if not rewards.dtype.is_floating_point:
        rewards = rewards.float()
    if rewards.numel() == 0:
        empty = torch.zeros((), dtype=torch.int64, device=rewards.device)
        return GroupAdvantages(rewards.clone(), torch.zeros_like(group_ids, dtype=torch.bool), empty, empty)

    _, inverse, counts = torch.unique(group_ids, return_inverse=True, return_counts=True)  # [N], [U]
    num_groups = counts.numel()
    counts_f = counts.to(rewards.dtype)  # [U]
    sums = rewards.new_zeros(num_groups).index_add_(0, inverse, rewards)  # [U]
    means = sums / counts_f  # [U]
    centered = rewards - means[inverse]  # [N]
    g_max = rewards.new_full((num_groups,), -math.inf).scatter_reduce_(0, inverse, rewards, "amax")  # [U]
    g_min = rewards.new_full((num_groups,), math.inf).scatter_reduce_(0, inverse, rewards, "amin")  # [U]
    zero_var_group = g_max == g_min  # [U]
    zero_var_row = zero_var_group[inverse]  # [N]

    if scale == "group":
        sq = rewards.new_zeros(num_groups).index_add_(0, inverse, centered.pow(2))  # [U]
        dof = (counts_f - 1.0).clamp_min(1.0)  # groups of one are zero-variance anyway
        denom = (sq / dof).sqrt()[inverse] + eps  # [N]
    elif scale == "batch":
        batch_std = rewards.std() if rewards.numel() > 1 else rewards.new_zeros(())
        denom = batch_std + eps
    else:
        denom = rewards.new_ones(())
    advantage = torch.where(zero_var_row, torch.zeros_like(centered), centered / denom)  # [N]
    return GroupAdvantages(advantage, zero_var_row, zero_var_group.sum(),
                           counts.new_tensor(num_groups))

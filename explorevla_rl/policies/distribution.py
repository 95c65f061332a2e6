"""`TrajectoryDistribution`: the policy's distribution over whole trajectories under a noise model.

A ``torch.distributions.Distribution`` that TorchRL's ``ProbabilisticActor`` samples from and that
`explorevla_rl.losses.GRPOLoss` scores: its event is one trajectory ``[P, 3]``, its log-prob the
Gaussian log-density of the noise coefficients that produce the trajectory from the mean
(`explorevla_rl.policies.noise`), its deterministic sample the planner's mean. Analytic KLs between two
such distributions are registered with ``torch.distributions.kl_divergence``.

Example:
    >>> import torch
    >>> from explorevla_rl.policies.distribution import TrajectoryDistribution
    >>> from explorevla_rl.policies.noise import KinematicNoise
    >>> loc = torch.zeros(4, 8, 3)
    >>> loc[..., 0] = torch.arange(1.0, 9.0)
    >>> dist = TrajectoryDistribution(loc, torch.ones_like(loc), noise=KinematicNoise())
    >>> action = dist.sample()
    >>> action.shape, dist.log_prob(action).shape, torch.equal(dist.deterministic_sample, loc)
    (torch.Size([4, 8, 3]), torch.Size([4]), True)
    >>> moved = TrajectoryDistribution(loc + 0.1, torch.ones_like(loc), noise=KinematicNoise())
    >>> bool(torch.distributions.kl_divergence(moved, dist).min() > 0)
    True
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from torch import Tensor
from torch import distributions as D

from explorevla_rl.policies.noise import NoiseModel, PerPoseNoise

__all__ = ["TrajectoryDistribution", "action_from_noise", "noise_shape_of"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class TrajectoryDistribution(D.Distribution):
    """Trajectories ``loc + B(loc) (std * eps)``, ``eps ~ N(0, I_K)`` (`NoiseModel`), one event per row.

    Args:
        loc: the planner's mean trajectory ``[*R, P, 3]``.
        scale: the planner's own std ``[*R, P, 3]`` (used by `PerPoseNoise`; fixed-std models ignore it).
        noise: the noise model (default `PerPoseNoise`: TorchRL's ``IndependentNormal`` over ``[P, 3]``).

    Shapes:
        sample() -> [*R, P, 3]; log_prob(action [*R, P, 3]) -> [*R]; entropy() -> [*R] (of the
        coefficients); from_noise(eps [*R, K]) -> [*R, P, 3]; hold_residual(other) -> [*R, P, 3]

    Example:
        >>> import torch
        >>> loc, scale = torch.zeros(2, 8, 3), torch.full((2, 8, 3), 0.5)
        >>> per_pose = TrajectoryDistribution(loc, scale)
        >>> torchrl_normal = torch.distributions.Independent(torch.distributions.Normal(loc, scale), 2)
        >>> a = per_pose.sample()
        >>> torch.allclose(per_pose.log_prob(a), torchrl_normal.log_prob(a))
        True
    """

    arg_constraints: ClassVar[dict] = {}
    has_rsample = False

    def __init__(self, loc: Tensor, scale: Tensor, *, noise: NoiseModel | None = None) -> None:
        noise = PerPoseNoise() if noise is None else noise
        if loc.shape != scale.shape or loc.ndim < 2:
            raise ValueError(f"TrajectoryDistribution needs loc and scale of one shape [*R, P, 3], got "
                             f"{tuple(loc.shape)} and {tuple(scale.shape)}")
        self.loc, self.scale, self.noise = loc, scale, noise
        self.std = noise.std(loc, scale)  # [*R, K]
        super().__init__(batch_shape=loc.shape[:-2], event_shape=loc.shape[-2:], validate_args=False)

    # ---- what TorchRL reads
    @property
    def mean(self) -> Tensor:
        return self.loc

    @property
    def mode(self) -> Tensor:
        return self.loc

    @property
    def deterministic_sample(self) -> Tensor:
        return self.loc

    @property
    def noise_shape(self) -> torch.Size:
        """Shape of the standard-normal draw of one row: ``[K]``."""
        return torch.Size([self.noise.num_coefficients])

    def from_noise(self, eps: Tensor) -> Tensor:
        """The trajectory made by standard-normal ``eps`` ``[*S, *R, K]`` (any leading sample dims)."""
        extra = eps.ndim - len(self.batch_shape) - 1
        loc = self.loc.expand(*eps.shape[:extra], *self.loc.shape)
        return self.noise.perturb(loc, self.std * eps)

    @torch.no_grad()
    def sample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> Tensor:
        shape = torch.Size(sample_shape) + self.batch_shape + self.noise_shape
        return self.from_noise(torch.randn(shape, dtype=self.loc.dtype, device=self.loc.device))

    def coefficients(self, action: Tensor) -> Tensor:
        """The noise coefficients of ``action`` around this mean. Shapes: [*S, *R, P, 3] -> [*S, *R, K]."""
        loc = self.loc.expand_as(action)
        return self.noise.coefficients(action, loc)

    def log_prob(self, action: Tensor) -> Tensor:
        z = self.coefficients(action) / self.std  # [*S, *R, K]
        return (-0.5 * z.pow(2) - self.std.log() - _LOG_SQRT_2PI).sum(-1)

    def entropy(self) -> Tensor:
        return (0.5 + _LOG_SQRT_2PI + self.std.log()).sum(-1)

    def hold_residual(self, other: TrajectoryDistribution) -> Tensor:
        """How far this mean moved from ``other``'s in directions ``other`` does not explore, ``[*R, P, 3]``.
        """
        return self.noise.hold_residual(self.loc, other.loc)


def noise_shape_of(dist: D.Distribution) -> torch.Size:
    """The standard-normal noise one sample of ``dist`` takes: ``[K]`` coefficients of a
    `TrajectoryDistribution`, the event shape ``[P, 3]`` of a plain Gaussian (a user's actor)."""
    return getattr(dist, "noise_shape", dist.event_shape)


def action_from_noise(dist: D.Distribution, eps: Tensor) -> Tensor:
    """The trajectories ``[*R, P, 3]`` that standard-normal noise ``eps`` ``[*R, *noise_shape_of(dist)]``
    gives: a `TrajectoryDistribution` maps it through its noise model, a plain Gaussian is
    ``mean + stddev * eps``. Shared noise (seeded, sharded, fixed probe noise) goes through here."""
    if isinstance(dist, TrajectoryDistribution):
        return dist.from_noise(eps)
    return dist.mean + dist.stddev * eps


@D.register_kl(TrajectoryDistribution, TrajectoryDistribution)
def _kl_trajectory(p: TrajectoryDistribution, q: TrajectoryDistribution) -> Tensor:
    """``KL(p || q)`` of the coefficient Gaussians, both in ``q``'s coefficients (``p``'s mean seen from
    ``q``'s): ``sum_k log(s_q / s_p) + (s_p^2 + m^2) / (2 s_q^2) - 1/2``; held directions are not in it."""
    if type(p.noise) is not type(q.noise):
        raise ValueError(f"no KL between trajectory distributions of other noise models ({p.noise!r} vs "
                         f"{q.noise!r})")
    m = q.coefficients(p.loc)  # [*R, K]
    var_ratio = (p.std / q.std).pow(2)
    return 0.5 * (var_ratio + (m / q.std).pow(2) - 1.0 - var_ratio.log()).sum(-1)

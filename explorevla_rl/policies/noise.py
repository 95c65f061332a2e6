"""Trajectory noise models: how the policy explores around its planned mean, with exact log-probs.

Every model is linear-Gaussian in ``K`` coefficients: a sample is ``loc + B(loc) (std * eps)`` with
``eps ~ N(0, I_K)``; its log-prob under a policy with mean ``loc'`` is the Gaussian log-density of the
coefficients that least squares recovers from ``action - loc'`` (`functional.basis_coefficients`), so
the GRPO ratio of a stored action is exact for the distribution of those coefficients. The mean is
always the planner's own ``loc`` (a deterministic plan is never perturbed).

* `PerPoseNoise`: an independent Gaussian on each of the ``P x 3`` coordinates with the planner's own
  ``scale`` (optionally floored): the basis is the identity, nothing is held.
* `TimeBasisNoise`: ``degree`` smooth time-basis coefficients ``(t/T)^j`` on x and on y (metres) with
  fixed stds; the heading is ``"derived"`` (turned by the change of the path's direction) or ``"held"``.
* `KinematicNoise`: smooth speed offsets (m/s, from 0 at the current pose) and direction offsets (rad)
  along the mean path, integrated into poses with headings that follow the path: every sample is a
  drivable variation of the plan.

Coordinates outside a model's span are *held*: the coefficients ignore them. `NoiseModel.hold_residual`
measures how far a mean has moved in held directions (no KL sees that move), which `GRPOLoss`
penalises with ``hold_coef``.

Example:
    >>> import torch
    >>> from explorevla_rl.policies.noise import KinematicNoise
    >>> noise = KinematicNoise(degree=1, speed_std_mps=(1.0,), direction_std_rad=(0.05,))
    >>> loc = torch.zeros(2, 8, 3)
    >>> loc[..., 0] = torch.arange(1.0, 9.0)                 # straight ahead at 2 m/s
    >>> std = noise.std(loc, torch.ones_like(loc))          # [2, K]: fixed, the planner's scale unused
    >>> action = noise.perturb(loc, std * torch.randn(2, noise.num_coefficients))
    >>> c = noise.coefficients(action, loc)                 # recovered exactly
    >>> torch.allclose(noise.perturb(loc, c), action, atol=1e-5)
    True
    >>> float(noise.hold_residual(action, loc).abs().max()) < 1e-5   # a sample moves in explored directions
    True
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import ClassVar

import torch
from torch import Tensor

from explorevla_rl import schema
from explorevla_rl.angles import wrap_angle
from explorevla_rl.policies import functional as PF

__all__ = ["NOISE_MODELS", "KinematicNoise", "NoiseModel", "PerPoseNoise", "TimeBasisNoise", "make_noise"]

HEADINGS = ("derived", "held")


def _positive_stds(name: str, values: Sequence[float], degree: int) -> tuple[float, ...]:
    values = tuple(float(v) for v in values)
    if len(values) != degree:
        raise ValueError(f"{name} needs one std per time-basis coefficient (degree={degree}), got {values}")
    if not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"{name} must hold finite stds > 0, got {values}")
    return values


class NoiseModel(ABC):
    """The contract of a noise model (subclasses set `name` and implement `basis` and `std`).

    Shapes (R rows, P poses, K = `num_coefficients`):
        basis(loc [*R, P, 3]) -> [*R, P * 3, K]; std(loc, scale [*R, P, 3]) -> [*R, K];
        perturb(loc, c [*R, K]) -> action [*R, P, 3]; coefficients(action, loc) -> [*R, K];
        hold_residual(loc, ref_loc) -> [*R, P, 3]

    Example:
        >>> import torch
        >>> noise = TimeBasisNoise(degree=1, x_std_m=(1.0,), y_std_m=(0.2,), heading="held")
        >>> noise.num_coefficients, noise.perturb(torch.zeros(1, 8, 3), torch.tensor([[4.0, 0.0]]))[0, :, 0]
        (2, tensor([0.5000, 1.0000, 1.5000, 2.0000, 2.5000, 3.0000, 3.5000, 4.0000]))
    """

    name: ClassVar[str] = ""
    num_coefficients: int
    #: weight of each pose row (x, y, heading) in the least squares; zero rows are held
    row_weights: ClassVar[tuple[float, float, float]] = (1.0, 1.0, 1.0)

    def __init__(self, *, num_poses: int = schema.NUM_POSES,
                 interval_s: float = schema.POSE_INTERVAL_S) -> None:
        if num_poses < 1 or not interval_s > 0:
            raise ValueError(f"num_poses must be >= 1 and interval_s > 0, got {num_poses}, {interval_s}")
        self.num_poses, self.interval_s = int(num_poses), float(interval_s)

    # ---- what a subclass provides
    @abstractmethod
    def basis(self, loc: Tensor) -> Tensor:
        """The offsets' basis ``[*R, P * 3, K]`` around the planned ``loc`` ``[*R, P, 3]``."""

    @abstractmethod
    def std(self, loc: Tensor, scale: Tensor) -> Tensor:
        """The coefficients' stds ``[*R, K]`` (``scale``: the planner's own std, ``[*R, P, 3]``)."""

    def config(self) -> dict[str, object]:
        """The constructor's arguments (for checkpoints and logs)."""
        return {}

    # ---- shared linear-Gaussian machinery
    def _weights(self, like: Tensor) -> Tensor:
        return torch.tensor(self.row_weights, dtype=like.dtype, device=like.device).repeat(self.num_poses)

    def _check(self, loc: Tensor) -> None:
        if loc.shape[-2:] != (self.num_poses, 3):
            raise ValueError(f"{type(self).__name__}: trajectories must be [*R, {self.num_poses}, 3] "
                             f"(x, y, heading), got {tuple(loc.shape)}")

    def perturb(self, loc: Tensor, coefficients: Tensor) -> Tensor:
        """``loc + B(loc) c``. Shapes: loc [*R, P, 3], coefficients [*R, K] -> [*R, P, 3]."""
        self._check(loc)
        delta = self.basis(loc) @ coefficients.unsqueeze(-1)  # [*R, P*3, 1]
        return loc + delta.reshape(loc.shape)

    def coefficients(self, action: Tensor, loc: Tensor) -> Tensor:
        """The coefficients ``c`` with ``action ~ loc + B(loc) c`` (weighted least squares over the rows).

        Shapes: action [*R, P, 3], loc [*R, P, 3] -> [*R, K]
        """
        self._check(loc)
        return PF.basis_coefficients(action - loc, self.basis(loc), row_weights=self._weights(loc))

    def hold_residual(self, loc: Tensor, ref_loc: Tensor) -> Tensor:
        """The part of ``loc - ref_loc`` that exploring around ``ref_loc`` cannot reach (held rows included).

        Shapes: loc [*R, P, 3], ref_loc [*R, P, 3] -> [*R, P, 3]
        """
        return loc - self.perturb(ref_loc, self.coefficients(loc, ref_loc))

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.config().items())
        return f"{type(self).__name__}({args})"


class PerPoseNoise(NoiseModel):
    """Independent Gaussian noise on every coordinate, with the planner's own ``scale`` (TorchRL's
    ``IndependentNormal`` over ``[P, 3]``). ``min_std`` floors the scale (``None``: no floor).

    Example:
        >>> import torch
        >>> noise = PerPoseNoise(min_std=0.5)
        >>> noise.std(torch.zeros(1, 8, 3), torch.full((1, 8, 3), 0.1))[0, :3]
        tensor([0.5000, 0.5000, 0.5000])
    """

    name = "per_pose"

    def __init__(self, *, min_std: float | None = None, num_poses: int = schema.NUM_POSES,
                 interval_s: float = schema.POSE_INTERVAL_S) -> None:
        super().__init__(num_poses=num_poses, interval_s=interval_s)
        if min_std is not None and not (math.isfinite(min_std) and min_std > 0):
            raise ValueError(f"PerPoseNoise min_std must be a finite std > 0 or None, got {min_std}")
        self.min_std = None if min_std is None else float(min_std)
        self.num_coefficients = self.num_poses * 3

    def config(self) -> dict[str, object]:
        return {"min_std": self.min_std}

    def basis(self, loc: Tensor) -> Tensor:
        return torch.eye(self.num_coefficients, dtype=loc.dtype, device=loc.device)

    def std(self, loc: Tensor, scale: Tensor) -> Tensor:
        std = scale if self.min_std is None else scale.clamp(min=self.min_std)
        return std.reshape(*std.shape[:-2], -1)  # [*R, P*3]

    # the identity basis in closed form (no [P*3, P*3] solve per row)
    def perturb(self, loc: Tensor, coefficients: Tensor) -> Tensor:
        self._check(loc)
        return loc + coefficients.reshape(loc.shape)

    def coefficients(self, action: Tensor, loc: Tensor) -> Tensor:
        self._check(loc)
        return (action - loc).reshape(*loc.shape[:-2], -1)

    def hold_residual(self, loc: Tensor, ref_loc: Tensor) -> Tensor:
        return torch.zeros_like(loc)


class TimeBasisNoise(NoiseModel):
    """Smooth noise on a time basis: ``degree`` coefficients of ``(t/T)^j`` on x and on y, fixed stds.

    ``heading="derived"``: each pose's heading turns by the change of the path's direction at that pose
    (the sample stays consistent with its path); ``"held"``: headings are left as planned. Either way the
    headings do not enter the coefficients (they are held rows), so the log-prob is that of the 2 x degree
    coefficients.

    Example:
        >>> import torch
        >>> noise = TimeBasisNoise(degree=2, x_std_m=(1.0, 0.5), y_std_m=(0.3, 0.3))
        >>> loc = torch.zeros(3, 8, 3)
        >>> loc[..., 0] = torch.arange(1.0, 9.0)
        >>> action = noise.perturb(loc, torch.tensor([[0.0, 0.0, 0.0, 1.0]]).expand(3, 4))  # bend left
        >>> bool((action[:, -1, 2] > 0).all()), noise.coefficients(action, loc)[0].tolist()
        (True, [0.0, 0.0, 0.0, 1.0])
    """

    name = "time_basis"
    row_weights = (1.0, 1.0, 0.0)

    def __init__(self, *, degree: int = 2, x_std_m: Sequence[float] = (1.0, 1.0),
                 y_std_m: Sequence[float] = (0.3, 0.3), heading: str = "derived",
                 num_poses: int = schema.NUM_POSES, interval_s: float = schema.POSE_INTERVAL_S) -> None:
        super().__init__(num_poses=num_poses, interval_s=interval_s)
        if heading not in HEADINGS:
            raise ValueError(f"TimeBasisNoise heading must be one of {HEADINGS}, got {heading!r}")
        self.degree = int(degree)
        self.x_std_m = _positive_stds("x_std_m", x_std_m, self.degree)
        self.y_std_m = _positive_stds("y_std_m", y_std_m, self.degree)
        self.heading = heading
        self.num_coefficients = 2 * self.degree

    def config(self) -> dict[str, object]:
        return {"degree": self.degree, "x_std_m": list(self.x_std_m), "y_std_m": list(self.y_std_m),
                "heading": self.heading}

    def basis(self, loc: Tensor) -> Tensor:
        return PF.time_basis_pose_basis(self.num_poses, degree=self.degree, interval_s=self.interval_s,
                                        axes=(0, 1), like=loc)  # [P*3, K]

    def std(self, loc: Tensor, scale: Tensor) -> Tensor:
        std = torch.tensor((*self.x_std_m, *self.y_std_m), dtype=loc.dtype, device=loc.device)
        return std.expand(*loc.shape[:-2], self.num_coefficients)

    def perturb(self, loc: Tensor, coefficients: Tensor) -> Tensor:
        action = super().perturb(loc, coefficients)
        if self.heading == "held":
            return action
        turn = PF.segment_directions(action) - PF.segment_directions(loc)  # [*R, P]
        # a pose's heading turns with the mean of the segments before and after it (the last: before)
        after = torch.cat([turn[..., 1:], turn[..., -1:]], dim=-1)
        heading = loc[..., 2] + wrap_angle(0.5 * (wrap_angle(turn) + wrap_angle(after)))
        return torch.cat([action[..., :2], heading[..., None]], dim=-1)


class KinematicNoise(NoiseModel):
    """Smooth speed and direction offsets along the planned path (`functional.kinematic_basis`).

    ``speed_std_mps[j]`` is the std of the ``(t/T)^(j+1)`` speed offset (m/s at the horizon),
    ``direction_std_rad[j]`` that of the direction offset (rad at the horizon). Offsets start from zero at
    the current pose, so a sample neither jumps in speed nor in heading, and its headings turn with its
    path. Every pose row (x, y, heading) enters the coefficients. With ``explore_direction=False`` only
    the speed offsets are explored (``K = degree``): the path's shape is held, so `hold_residual` measures
    any sideways move of the mean (and ``direction_std_rad`` is unused).

    ``smoothing_std > 0`` adds one last coefficient: the step from the plan towards its degree-
    ``smoothing_degree`` polynomial fit in time (`functional.smoothing_column`; 1 = the fit itself), with
    that std. It is the one direction here that can remove a plan's pose-to-pose jitter (a stage-1 plan
    whose last pose falls short fails comfort); along a plan that is smooth already it moves the plan by at
    most `functional.MIN_SMOOTHING_M`.

    Example:
        >>> import torch
        >>> noise = KinematicNoise()
        >>> loc = torch.zeros(1, 8, 3)
        >>> loc[..., 0] = 2.5 * torch.arange(1.0, 9.0)          # 5 m/s straight ahead
        >>> faster = noise.perturb(loc, torch.tensor([[2.0, 0.0, 0.0, 0.0]]))  # +2 m/s by 4 s
        >>> round(float(faster[0, -1, 0] - loc[0, -1, 0]), 2)   # metres gained: dt * sum of the offsets
        4.0
    """

    name = "kinematic"

    def __init__(self, *, degree: int = 2, speed_std_mps: Sequence[float] = (1.0, 0.5),
                 direction_std_rad: Sequence[float] = (0.03, 0.03), explore_direction: bool = True,
                 smoothing_std: float = 0.0, smoothing_degree: int = PF.SMOOTHING_DEGREE,
                 num_poses: int = schema.NUM_POSES, interval_s: float = schema.POSE_INTERVAL_S) -> None:
        super().__init__(num_poses=num_poses, interval_s=interval_s)
        if not isinstance(explore_direction, bool):
            raise ValueError(f"explore_direction must be True or False, got {explore_direction!r}")
        self.degree = int(degree)
        self.speed_std_mps = _positive_stds("speed_std_mps", speed_std_mps, self.degree)
        self.direction_std_rad = _positive_stds("direction_std_rad", direction_std_rad, self.degree)
        self.explore_direction = explore_direction
        self.smoothing_std = float(smoothing_std)
        if not (math.isfinite(self.smoothing_std) and self.smoothing_std >= 0):
            raise ValueError(f"smoothing_std must be a finite std >= 0 (0: no smoothing coefficient), "
                             f"got {smoothing_std}")
        self.smoothing_degree = int(smoothing_degree)
        try:
            self._fit = PF.pose_fit_matrix(self.num_poses, self.interval_s, degree=self.smoothing_degree)
        except ValueError as err:
            raise ValueError(f"smoothing_degree: {err}") from None
        self.num_coefficients = (2 if explore_direction else 1) * self.degree + (self.smoothing_std > 0)

    def config(self) -> dict[str, object]:
        return {"degree": self.degree, "speed_std_mps": list(self.speed_std_mps),
                "direction_std_rad": list(self.direction_std_rad),
                "explore_direction": self.explore_direction,
                "smoothing_std": self.smoothing_std, "smoothing_degree": self.smoothing_degree}

    def basis(self, loc: Tensor) -> Tensor:
        basis = PF.kinematic_basis(loc, degree=self.degree, interval_s=self.interval_s)  # [*R, P*3, 2J]
        basis = basis if self.explore_direction else basis[..., : self.degree]
        if self.smoothing_std > 0:
            smooth = PF.smoothing_column(loc, self._fit)  # [*R, P*3, 1]
            basis = torch.cat([basis, smooth], dim=-1)  # [*R, P*3, K]: ..., the step to the fit
        return basis  # [*R, P*3, K]

    def std(self, loc: Tensor, scale: Tensor) -> Tensor:
        stds = (*self.speed_std_mps, *(self.direction_std_rad if self.explore_direction else ()),
                *((self.smoothing_std,) if self.smoothing_std > 0 else ()))
        std = torch.tensor(stds, dtype=loc.dtype, device=loc.device)
        return std.expand(*loc.shape[:-2], self.num_coefficients)


#: noise model names (``GRPOConfig.noise``) -> classes
NOISE_MODELS: dict[str, type[NoiseModel]] = {
    m.name: m for m in (PerPoseNoise, TimeBasisNoise, KinematicNoise)}


def make_noise(name: str, **kwargs: object) -> NoiseModel:
    """The noise model called ``name`` (`NOISE_MODELS`), built with ``kwargs``.

    Example:
        >>> make_noise("kinematic", degree=1, speed_std_mps=[0.5], direction_std_rad=[0.02])
        KinematicNoise(degree=1, speed_std_mps=[0.5], direction_std_rad=[0.02], explore_direction=True,
                       smoothing_std=0.0, smoothing_degree=2)
    """
    if name not in NOISE_MODELS:
        raise ValueError(f"unknown noise model {name!r}; choose one of {sorted(NOISE_MODELS)}")
    try:
        return NOISE_MODELS[name](**kwargs)
    except TypeError as err:
        raise ValueError(f"noise model {name!r} got unexpected settings {sorted(kwargs)}: {err}") from err

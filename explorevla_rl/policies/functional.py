"""Pure maths of trajectory exploration noise: time bases, segment frames, linear-Gaussian coefficients.

A noise model perturbs the planner's mean trajectory ``loc`` ``[*R, P, 3]`` (x, y in metres, heading in
radians, rear-axle frame) by ``B(loc) c`` with ``K`` coefficients ``c``: ``B`` is a ``[*R, P * 3, K]``
basis in pose space. Coefficients are recovered from a trajectory by weighted least squares over the
pose rows (`basis_coefficients`), exactly for trajectories the same ``loc`` produced. No modules, no state.

Example:
    >>> import torch
    >>> from explorevla_rl.policies import functional as PF
    >>> PF.time_basis(torch.tensor([1.0, 2.0, 4.0]), horizon_s=4.0, degree=2)
    tensor([[0.2500, 0.0625],
            [0.5000, 0.2500],
            [1.0000, 1.0000]])
    >>> loc = torch.zeros(1, 8, 3)
    >>> loc[..., 0] = torch.arange(1.0, 9.0)                      # straight ahead, 2 m/s
    >>> basis = PF.kinematic_basis(loc, degree=1, interval_s=0.5)   # [1, 24, 2]: speed, direction
    >>> action = loc + (basis @ torch.tensor([1.0, 0.1])).view(1, 8, 3)
    >>> PF.basis_coefficients(action - loc, basis)                 # the coefficients come back
    tensor([[1.0000, 0.1000]])
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "basis_coefficients",
    "kinematic_basis",
    "polynomial_fit_matrix",
    "pose_fit_matrix",
    "pose_times_s",
    "segment_directions",
    "smoothing_column",
    "time_basis",
    "time_basis_pose_basis",
]

#: length (m) added along the mean heading when a segment's direction is taken: a stopped plan's
#: segments then point where the car points, and the direction stays smooth in ``loc``
MIN_SEGMENT_M = 0.1
#: length (m) of a fixed jitter direction added to `smoothing_column`, so that the column of a plan that
#: is smooth already does not vanish (its least squares stay regular); a step of 1 along it moves a pose
#: by at most this much beyond the fit
MIN_SMOOTHING_M = 0.05
#: degree of the polynomial fit that smoothing steps towards unless told: a constant acceleration per axis
#: (the best fit of stage-1 plans on the synthetic world, `benchmarks/stage1_smoothing.py`)
SMOOTHING_DEGREE = 2


def pose_times_s(num_poses: int, interval_s: float, *, like: Tensor) -> Tensor:
    """Times of the poses after the current one: ``interval_s * (1 .. P)``. Shapes: -> [P]."""
    return interval_s * torch.arange(1, num_poses + 1, dtype=like.dtype, device=like.device)


def time_basis(times_s: Tensor, *, horizon_s: float, degree: int) -> Tensor:
    """Polynomial time basis ``(t / horizon)^j``, ``j = 1 .. degree``: zero at ``t = 0``, one at the horizon.

    Shapes:
        times_s [T] -> [T, degree]
    """
    if degree < 1:
        raise ValueError(f"degree must be >= 1, got {degree}")
    powers = torch.arange(1, degree + 1, dtype=times_s.dtype, device=times_s.device)
    return (times_s[:, None] / horizon_s) ** powers  # [T, J]


def polynomial_fit_matrix(times_s: Tensor, *, degree: int) -> Tensor:
    """The least-squares fit onto `time_basis` (polynomials of ``degree``, 0 at ``t = 0``) as a matrix.

    ``F @ values`` replaces ``values`` at ``times_s`` by their fitted polynomial (through the current pose).

    Shapes:
        times_s [T] -> F [T, T]
    """
    if not 1 <= degree < len(times_s):
        raise ValueError(f"a polynomial fit of {len(times_s)} poses needs a degree in 1 .. "
                         f"{len(times_s) - 1}, got {degree}")
    phi = time_basis(times_s, horizon_s=float(times_s[-1]), degree=degree)  # [T, J]
    return phi @ torch.linalg.pinv(phi)  # [T, T]


def pose_fit_matrix(num_poses: int, interval_s: float, *, degree: int) -> Tensor:
    """`polynomial_fit_matrix` of a plan's pose times ``interval_s * (1 .. P)``, in float64.

    Shapes:
        -> F [P, P]
    """
    times = pose_times_s(num_poses, interval_s, like=torch.zeros((), dtype=torch.float64))  # [P]
    return polynomial_fit_matrix(times, degree=degree)


def smoothing_column(loc: Tensor, fit: Tensor, *, min_smoothing_m: float = MIN_SMOOTHING_M) -> Tensor:
    """The pose-space direction from a plan to its polynomial fit in time (x, y and heading alike).

    ``fit`` is the plan's `pose_fit_matrix`. Moving ``loc`` one unit along the column
    replaces every axis of the plan by its least-squares polynomial in time through the current pose: the
    plan without its pose-to-pose jitter (a fit of degree 2 has a constant acceleration on each axis).
    Added to it, a fixed direction of ``min_smoothing_m`` metres (the fit's residual of a bump at the last
    pose's x) keeps the column of a plan that is such a polynomial already from vanishing.

    Shapes:
        loc [*R, P, 3], fit [P, P] -> [*R, P * 3, 1] (rows pose-major, as every basis here)
    """
    P = loc.shape[-2]
    fit = fit.to(dtype=loc.dtype, device=loc.device)
    floor = fit[:, -1] - torch.eye(P, dtype=loc.dtype, device=loc.device)[:, -1]  # [P]: a bump at pose P
    floor_xyh = torch.zeros(P, 3, dtype=loc.dtype, device=loc.device)
    floor_xyh[:, 0] = min_smoothing_m * floor / floor.norm()
    column = fit @ loc - loc + floor_xyh  # [*R, P, 3]
    return column.reshape(*loc.shape[:-2], P * 3, 1)  # [*R, P*3, 1]


def time_basis_pose_basis(num_poses: int, *, degree: int, interval_s: float, axes: tuple[int, ...],
                          like: Tensor) -> Tensor:
    """A pose-space basis: ``degree`` time-basis coefficients for each axis in ``axes`` (0 x, 1 y, 2 heading).

    Column ``a * degree + j`` moves axis ``axes[a]`` of every pose by ``(t_k / T)^(j + 1)``.

    Shapes:
        -> [P * 3, len(axes) * degree] (rows ordered pose-major: x_1, y_1, h_1, x_2, ...)
    """
    times = pose_times_s(num_poses, interval_s, like=like)  # [P]
    phi = time_basis(times, horizon_s=float(times[-1]), degree=degree)  # [P, J]
    basis = like.new_zeros(num_poses, 3, len(axes), degree)
    for a, axis in enumerate(axes):
        basis[:, axis, a, :] = phi
    return basis.reshape(num_poses * 3, len(axes) * degree)  # [P*3, K]


def segment_directions(loc: Tensor, *, min_segment_m: float = MIN_SEGMENT_M) -> Tensor:
    """Direction (rad) of each segment of the planned path, from the origin through the P poses.

    The segment ``p_{k-1} -> p_k`` plus ``min_segment_m`` along the mean of the two poses' headings
    (the current pose has heading 0): the chord's direction when the car moves, its heading when it stands.

    Shapes:
        loc [*R, P, 3] -> [*R, P]
    """
    xy, heading = loc[..., :2], loc[..., 2]
    prev_xy = torch.cat([torch.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], dim=-2)  # [*R, P, 2]
    prev_h = torch.cat([torch.zeros_like(heading[..., :1]), heading[..., :-1]], dim=-1)  # [*R, P]
    mid_h = torch.atan2(torch.sin(prev_h) + torch.sin(heading), torch.cos(prev_h) + torch.cos(heading))
    chord = xy - prev_xy
    vx = chord[..., 0] + min_segment_m * torch.cos(mid_h)
    vy = chord[..., 1] + min_segment_m * torch.sin(mid_h)
    return torch.atan2(vy, vx)


def kinematic_basis(loc: Tensor, *, degree: int, interval_s: float,
                    min_segment_m: float = MIN_SEGMENT_M) -> Tensor:
    """A pose-space basis of smooth speed and direction offsets along the planned path (first order).

    Coefficients ``[speed_1 .. speed_J, direction_1 .. direction_J]``: segment k (time ``t_k - dt/2`` at its
    middle) is lengthened along its direction by ``dt * sum_j speed_j (t / T)^j`` metres (a speed offset
    in m/s that starts at 0: no jump from the current speed) and turned by ``sum_j direction_j (t / T)^j``
    radians, which to first order moves it sideways by its length times that angle; the poses are the
    running sums of the segments, and each pose's heading turns by the direction offset at its time.

    Shapes:
        loc [*R, P, 3] -> [*R, P * 3, 2 * degree]
    """
    P = loc.shape[-2]
    times = pose_times_s(P, interval_s, like=loc)  # [P]
    horizon = float(times[-1])
    phi_pose = time_basis(times, horizon_s=horizon, degree=degree)  # [P, J]
    phi_mid = time_basis(times - 0.5 * interval_s, horizon_s=horizon, degree=degree)  # [P, J]
    direction = segment_directions(loc, min_segment_m=min_segment_m)  # [*R, P]
    along = torch.stack([torch.cos(direction), torch.sin(direction)], dim=-1)  # [*R, P, 2]
    normal = torch.stack([-torch.sin(direction), torch.cos(direction)], dim=-1)  # [*R, P, 2]
    xy = loc[..., :2]
    prev_xy = torch.cat([torch.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], dim=-2)
    length = ((xy - prev_xy).pow(2).sum(-1) + min_segment_m**2).sqrt()  # [*R, P], >= min_segment_m
    speed_seg = interval_s * along[..., :, None, :] * phi_mid[:, :, None]  # [*R, P, J, 2]
    turn_seg = (length[..., None, None] * normal[..., :, None, :]) * phi_mid[:, :, None]  # [*R, P, J, 2]
    speed_xy = speed_seg.cumsum(dim=-3)  # [*R, P, J, 2]: a pose moves with every segment before it
    turn_xy = turn_seg.cumsum(dim=-3)
    zeros = torch.zeros_like(speed_xy[..., :1])  # [*R, P, J, 1]
    speed_cols = torch.cat([speed_xy, zeros], dim=-1)  # [*R, P, J, 3]
    turn_h = phi_pose.expand_as(zeros[..., 0])[..., None]  # [*R, P, J, 1]
    turn_cols = torch.cat([turn_xy, turn_h], dim=-1)  # [*R, P, J, 3]
    basis = torch.cat([speed_cols, turn_cols], dim=-2)  # [*R, P, 2J, 3]
    return basis.transpose(-1, -2).reshape(*loc.shape[:-2], P * 3, 2 * degree)  # [*R, P*3, K]


def basis_coefficients(delta: Tensor, basis: Tensor, *, row_weights: Tensor | None = None) -> Tensor:
    """Weighted least-squares coefficients ``c`` of ``delta ~ basis @ c`` (exact for ``delta`` in the span).

    ``row_weights`` (one per pose row, ``[P * 3]``) weigh the rows; a zero weight leaves a row out (a
    heading that the coefficients do not determine, say). Solved through the ``K x K`` normal equations.

    Shapes:
        delta [*R, P, 3], basis [*R, P * 3, K] (or [P * 3, K]), row_weights [P * 3] -> [*R, K]
    """
    flat = delta.reshape(*delta.shape[:-2], -1, 1)  # [*R, P*3, 1]
    weighted = basis if row_weights is None else basis * row_weights[:, None]  # [*R, P*3, K]
    gram = weighted.transpose(-1, -2) @ basis  # [*R, K, K]
    rhs = weighted.transpose(-1, -2) @ flat  # [*R, K, 1]
    return torch.linalg.solve(gram, rhs).squeeze(-1)  # [*R, K]

"""NAVSIM's PDM simulation: two-stage LQR tracker + kinematic bicycle model, batched over proposals.

A vectorized re-implementation of ``PDMSimulator.simulate_proposals`` (``BatchLQRTracker`` and
``BatchKinematicBicycleModel``, identical in NAVSIM v1.1 and v2.2), float64 throughout:

1. Fit a velocity profile (least squares over the 40 displacements, with NAVSIM's banded-matrix
   regularizer, which is *not* a difference operator) and a curvature profile (second least squares,
   weighted by the fitted velocities). The velocity system's normal matrix does not depend on the
   proposal (``cos^2 + sin^2 = 1``), so the whole fit is one constant ``[40, 40]`` operator; the
   curvature systems reduce exactly to symmetric tridiagonal ones, solved by a batched Thomas sweep.
2. For each of the 40 steps: a longitudinal one-step LQR on the velocity 10 steps ahead (or the
   stopping P-controller), a lateral one-step LQR through the 10-step linearized lateral dynamics (their
   composition in closed form: polynomials in the speed and the commanded acceleration, with
   per-step curvature moments), then one explicit-Euler bicycle step with first-order lags on
   acceleration and steering (integrated with NAVSIM's ``TimePoint`` step, ``100000 us * 1e-6``).

Only the time loop is a Python loop; every other operation is over the whole batch, on the input's
device. The reformulations are exact in real arithmetic; against the official code the states agree to
round-off (checked to the 1e-8 storage rounding on all 200 parity cases, and to ~1e-12 against a
literal NumPy transcription in ``benchmarks/bench_simulation.py``).
"""

from __future__ import annotations

import functools
import math
from enum import IntEnum
from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "NUM_STEPS",
    "WHEEL_BASE_M",
    "StateIndex",
    "fit_curvature_profile",
    "fit_velocity_profile",
    "initial_state",
    "principal_value_by_floor",
    "simulate",
    "wrap_angle_by_rounding",
]

# Pacifica (nuPlan get_pacifica_parameters) and the tracker / motion-model defaults (spec section 2.3).
WHEEL_BASE_M = 3.089
NUM_STEPS = 40
DT_S = 0.1  # proposal_sampling.interval_length: the tracker's discretization time
DT_MODEL_S = int(DT_S * 1e6) * 1e-6  # TimePoint delta the bicycle model integrates with (0.0999...)
Q_LON, R_LON = 10.0, 1.0
Q_LAT = (1.0, 10.0, 0.0)
R_LAT = 1.0
HORIZON = 10
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
STOPPING_GAIN = 0.5
STOPPING_VELOCITY_MPS = 0.2
MAX_STEERING_RAD = math.pi / 3
ACCEL_TIME_CONSTANT_S = 0.2
STEERING_TIME_CONSTANT_S = 0.05
# one-step longitudinal LQR gain: -(q B) / (q B^2 + r) with B = N dt
LON_GAIN = -1.0 / (Q_LON * (HORIZON * DT_S) ** 2 + R_LON) * (HORIZON * DT_S) * Q_LON
ACCEL_ALPHA = DT_MODEL_S / (DT_MODEL_S + ACCEL_TIME_CONSTANT_S)
STEER_ALPHA = DT_MODEL_S / (DT_MODEL_S + STEERING_TIME_CONSTANT_S)


_TWO_PI = 2.0 * math.pi


class _LoopConstants(NamedTuple):
    """The simulation loop's scalar constants: floats here, 0-d tensors in `_simulate_rows` (once a call)."""

    dt: float | Tensor = DT_S
    dt_model: float | Tensor = DT_MODEL_S
    wheel_base: float | Tensor = WHEEL_BASE_M
    two_pi: float | Tensor = _TWO_PI
    pi: float | Tensor = math.pi
    stopping_velocity: float | Tensor = STOPPING_VELOCITY_MPS
    r_lat: float | Tensor = R_LAT
    q_heading: float | Tensor = Q_LAT[1]
    accel_alpha: float | Tensor = ACCEL_ALPHA
    neg_steer_alpha: float | Tensor = -STEER_ALPHA
    # the longitudinal gain is LON_GAIN when moving, -STOPPING_GAIN when stopping
    gain_moving: float | Tensor = (LON_GAIN + STOPPING_GAIN) + -STOPPING_GAIN
    gain_stop: float | Tensor = -STOPPING_GAIN


def wrap_angle_by_rounding(angle_rad: Tensor, two_pi: float | Tensor = _TWO_PI) -> Tensor:
    """`explorevla_rl.angles.wrap_angle` (NAVSIM ``normalize_angle``) to round-off:
    ``a - 2 pi round(a / 2 pi)``.

    Four cheap elementwise ops instead of three transcendental ones, in the hot loop (which passes
    ``two_pi`` as a 0-d tensor: the same values, without wrapping a float in every op).
    """
    return angle_rad - torch.round(angle_rad / two_pi) * two_pi


def principal_value_by_floor(
    angle_rad: Tensor, two_pi: float | Tensor = _TWO_PI, pi: float | Tensor = math.pi
) -> Tensor:
    """`explorevla_rl.angles.principal_value` (nuPlan's, ``[-pi, pi)``) to round-off:
    ``a - 2 pi floor((a + pi) / 2 pi)``.

    Cheaper than ``torch.remainder`` in the hot loop (constants as for `wrap_angle_by_rounding`).
    """
    return angle_rad - torch.floor((angle_rad + pi) / two_pi) * two_pi


class StateIndex(IntEnum):
    """Columns of a simulated state (rear axle; velocities and accelerations in the body frame).

    Example:
        >>> StateIndex.HEADING, len(StateIndex)
        (<StateIndex.HEADING: 2>, 11)
    """

    X = 0
    Y = 1
    HEADING = 2
    VELOCITY_X = 3
    VELOCITY_Y = 4
    ACCELERATION_X = 5
    ACCELERATION_Y = 6
    STEERING_ANGLE = 7
    STEERING_RATE = 8
    ANGULAR_VELOCITY = 9
    ANGULAR_ACCELERATION = 10


def _as_float64(value, device: torch.device | None) -> Tensor:
    """``value`` as a float64 tensor; numbers and lists go to float64 directly (through float32, a global
    x of 6.5e5 m would lose 3 cm and a speed 1e-7 m/s)."""
    if isinstance(value, Tensor):
        return value.to(device=device, dtype=torch.float64)
    return torch.as_tensor(value, dtype=torch.float64, device=device)


def initial_state(
    pose: Tensor, velocity_mps: Tensor, acceleration_mps2: Tensor, steering_rad: Tensor
) -> Tensor:
    """The first simulated state, as ``ego_state_to_state_array`` builds it from the logged ego state.

    Steering rate, yaw rate and yaw acceleration are 0 (the log has none); the tire steering angle is
    copied as given (0 in NAVSIM logs).

    Shapes:
        pose ``[..., 3]`` (global rear axle), velocity_mps ``[..., 2]`` and acceleration_mps2 ``[..., 2]``
        (body frame), steering_rad ``[...]``; returns ``[..., 11]`` in :class:`StateIndex` order.

    Example:
        >>> f64 = torch.float64
        >>> s = initial_state(torch.tensor([1.0, 2.0, 0.5], dtype=f64), torch.tensor([5.0, 0.0], dtype=f64),
        ...                   torch.tensor([0.25, 0.0], dtype=f64), torch.tensor(0.0, dtype=f64))
        >>> s.dtype, s.tolist()
        (torch.float64, [1.0, 2.0, 0.5, 5.0, 0.0, 0.25, 0.0, 0.0, 0.0, 0.0, 0.0])
    """
    dtype = torch.float64
    device = pose.device if isinstance(pose, Tensor) else None
    pose = _as_float64(pose, device)
    device = pose.device
    parts = {
        "pose": (pose, 3),
        "velocity_mps": (_as_float64(velocity_mps, device), 2),
        "acceleration_mps2": (_as_float64(acceleration_mps2, device), 2),
    }
    for name, (value, width) in parts.items():
        if value.ndim == 0 or value.shape[-1] != width:
            raise ValueError(
                f"initial_state: {name} must have a last axis of size {width}, got {tuple(value.shape)}"
            )
    steering = _as_float64(steering_rad, device)[..., None]
    lead = torch.broadcast_shapes(
        parts["pose"][0].shape[:-1],
        parts["velocity_mps"][0].shape[:-1],
        parts["acceleration_mps2"][0].shape[:-1],
        steering.shape[:-1],
    )
    zeros = torch.zeros((*lead, 3), dtype=dtype, device=device)
    return torch.cat(
        [
            parts["pose"][0].expand(*lead, 3),
            parts["velocity_mps"][0].expand(*lead, 2),
            parts["acceleration_mps2"][0].expand(*lead, 2),
            steering.expand(*lead, 1),
            zeros,
        ],
        dim=-1,
    )


# --------------------------------------------------------------------------------------------------
# Profiles of the tracked trajectory (get_velocity_curvature_profiles_with_derivatives_from_poses)


def _integration_weights(num: int) -> Tensor:
    """``w = (dt, dt^2, ..., dt^2)``: column weights of both least-squares design matrices (float64, CPU)."""
    w = torch.full((num,), DT_S**2, dtype=torch.float64)
    w[0] = DT_S
    return w


@functools.lru_cache(maxsize=16)
def _velocity_operator(num: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """Constant ``[M, M]`` map from along-heading displacements to the fitted velocity profile.

    The velocity fit solves ``(A^T A + lambda R^T R) z = A^T y`` with ``z = (v_0, a_0, ..., a_{M-2})``.
    ``A^T A`` does not depend on the proposal: ``(A^T A)[j, k] = w_j w_k (M - max(j, k))`` because
    every displacement row pair contributes ``cos^2 + sin^2 = 1``; and ``A^T y = w * revcumsum(s)``
    with ``s_i = cos(theta_i) dx_i + sin(theta_i) dy_i``. So ``v = s @ G`` with one constant ``G``
    that folds the reverse cumsum, the pseudo-inverse and the profile integration together.
    """
    w = _integration_weights(num)
    solver = torch.linalg.pinv(_velocity_normal(num))  # [M, M]: z = solver @ (A^T y)
    rev_cumsum = torch.triu(torch.ones(num, num, dtype=torch.float64))  # (A^T y)_j = w_j sum_{i >= j} s_i
    integrate = torch.zeros(num, num, dtype=torch.float64)  # v_i = v_0 + dt sum_{j < i} a_j
    integrate[0, :] = 1.0
    integrate[1:, 1:] = DT_S * torch.triu(torch.ones(num - 1, num - 1, dtype=torch.float64))
    operator = rev_cumsum.T @ torch.diag(w) @ solver.T @ integrate  # s [.., M] @ operator -> v [.., M]
    return operator.to(device=device, dtype=dtype)


def _velocity_normal(num: int) -> Tensor:
    """``A^T A + lambda R^T R`` of the velocity fit (float64, CPU); see :func:`_velocity_operator`."""
    w = _integration_weights(num)
    j = torch.arange(num, dtype=torch.float64)
    ata = w[:, None] * w[None, :] * (num - torch.maximum(j[:, None], j[None, :]))
    reg = _banded_regularizer(num)
    return ata + JERK_PENALTY * reg.T @ reg


def _banded_regularizer(num: int) -> Tensor:
    """NAVSIM's jerk regularizer: ``[0 | _make_banded_difference_matrix(M - 2)]``, quirk included.

    Its +1 band is overwritten by the -1 band except in the last row: ``R[r, r + 1] = -1`` for
    ``r < M - 2`` and ``R[M - 3, M - 1] = +1``.
    """
    reg = torch.zeros((num - 2, num), dtype=torch.float64)
    rows = torch.arange(num - 2)
    reg[rows, rows + 1] = -1.0
    reg[num - 3, num - 1] = 1.0
    return reg


def fit_velocity_profile(trajectory: Tensor) -> Tensor:
    """Least-squares velocity profile of a pose sequence (initial velocity + accelerations).

    Shapes:
        trajectory ``[..., N, 3]``; returns ``[..., N - 1]`` (m/s at the first N - 1 poses).
    """
    d = torch.diff(trajectory[..., :2], dim=-2)  # [..., M, 2]
    heading = trajectory[..., :-1, 2]
    along = torch.cos(heading) * d[..., 0] + torch.sin(heading) * d[..., 1]  # [..., M]
    return along @ _velocity_operator(along.shape[-1], trajectory.device, trajectory.dtype)


def fit_curvature_profile(trajectory: Tensor, velocity: Tensor) -> Tensor:
    """Least-squares curvature profile given the fitted velocities (initial curvature + rates).

    NAVSIM solves ``(C^T C + Q) x = C^T dtheta`` with ``C[i, 0] = dt v_i``, ``C[i, j] = dt^2 v_i``
    (``1 <= j <= i``), ``Q = diag(1e-10, 1e-2, ...)``, then integrates ``kappa_i = x_0 + dt sum x_1..i``.
    With ``W = diag(w)`` and ``U`` the upper-triangular matrix of ones, ``C^T C = W U D U^T W``
    (``D = diag(v^2)``), so the system becomes the symmetric tridiagonal
    ``(D + U^-1 W^-1 Q W^-1 U^-T) z = v * dtheta`` and the integrated profile is exactly ``z / dt``.
    The tridiagonal systems are solved by the Thomas algorithm (weakly diagonally dominant, so no
    pivoting is needed), batched; non-finite inputs propagate to NaN rows.

    Shapes:
        trajectory ``[..., N, 3]``, velocity ``[..., M]`` with ``M = N - 1``; returns ``[..., M]`` (1/m).
    """
    heading_t = trajectory[..., 2].movedim(-1, 0)  # [N, ...]
    return _curvature_time_major(heading_t, velocity.movedim(-1, 0)).movedim(0, -1)


def _curvature_time_major(heading_t: Tensor, velocity_t: Tensor) -> Tensor:
    """:func:`fit_curvature_profile` on time-major tensors: heading ``[N, ...]``, velocity ``[M, ...]``."""
    dtheta = wrap_angle_by_rounding(torch.diff(heading_t, dim=0))  # [M, ...]
    num = dtheta.shape[0]
    w = _integration_weights(num).tolist()
    q_scaled = [INITIAL_CURVATURE_PENALTY / w[0] ** 2] + [CURVATURE_RATE_PENALTY / wj**2 for wj in w[1:]]
    rhs = velocity_t * dtheta  # [M, ...]
    offsets = [q_scaled[m] + (q_scaled[m + 1] if m + 1 < num else 0.0) for m in range(num)]
    offsets_t = velocity_t.new_tensor(offsets).reshape(num, *([1] * (velocity_t.ndim - 1)))
    diag = (velocity_t * velocity_t + offsets_t).unbind(0)  # D plus the regularizer's diagonal, [M] x [...]
    rhs = rhs.unbind(0)
    # T[m, m + 1] = T[m + 1, m] = -q_scaled[m + 1]; Thomas forward sweep then back substitution
    upper = [-q for q in q_scaled[1:]]
    c_prime: list[Tensor] = []
    d_prime: list[Tensor] = []
    denom = diag[0]
    c_prime.append(upper[0] / denom)
    d_prime.append(rhs[0] / denom)
    for m in range(1, num):
        lower = upper[m - 1]
        denom = diag[m] - lower * c_prime[m - 1]
        if m < num - 1:
            c_prime.append(upper[m] / denom)
        d_prime.append((rhs[m] - lower * d_prime[m - 1]) / denom)
    z = [d_prime[-1]]
    for m in range(num - 2, -1, -1):
        z.append(d_prime[m] - c_prime[m] * z[-1])
    z.reverse()
    return torch.stack(z, dim=0) / DT_S  # [M, ...]


# --------------------------------------------------------------------------------------------------
# Simulation loop


def simulate(trajectory: Tensor, initial: Tensor) -> Tensor:
    """Track ``trajectory`` from ``initial`` with the LQR tracker and the kinematic bicycle model.

    Non-finite trajectories propagate to non-finite states (callers flag such rows invalid).

    Shapes:
        trajectory ``[..., 41, 3]`` (global x_m, y_m, heading_rad at 10 Hz), initial ``[..., 11]``
        (broadcast against trajectory's leading dims); returns ``[..., 41, 11]`` (:class:`StateIndex`),
        row 0 = ``initial``.

    Example:
        >>> t = torch.arange(41, dtype=torch.float64) * 0.1
        >>> ref = torch.stack([5.0 * t, torch.zeros_like(t), torch.zeros_like(t)], dim=-1)
        >>> s0 = initial_state(torch.zeros(3), torch.tensor([5.0, 0.0]), torch.zeros(2), torch.tensor(0.0))
        >>> states = simulate(ref, s0)
        >>> states.shape, round(states[-1, StateIndex.X].item(), 3), round(states[-1, StateIndex.Y].item(), 9)
        (torch.Size([41, 11]), 20.0, 0.0)
    """
    trajectory, initial, lead = _flat_inputs(trajectory, initial)
    return _simulate_rows(trajectory, initial).reshape(*lead, NUM_STEPS + 1, len(StateIndex))


def _flat_inputs(trajectory: Tensor, initial: Tensor) -> tuple[Tensor, Tensor, torch.Size]:
    """Check, promote to float64 and broadcast: ``[R, 41, 3]``, ``[R, 11]`` and the leading shape."""
    if trajectory.ndim < 2 or trajectory.shape[-2:] != (NUM_STEPS + 1, 3):
        raise ValueError(
            f"simulate expects trajectory [..., {NUM_STEPS + 1}, 3] (x, y, heading at 10 Hz), got "
            f"{tuple(trajectory.shape)}; resample trajectories with scoring.trajectory.resample_to_states"
        )
    if initial.shape[-1] != len(StateIndex):
        raise ValueError(f"simulate expects initial [..., {len(StateIndex)}], got {tuple(initial.shape)}")
    if not trajectory.is_floating_point():
        trajectory = trajectory.double()
    dtype = torch.promote_types(trajectory.dtype, torch.float64)
    trajectory = trajectory.to(dtype)
    initial = initial.to(device=trajectory.device, dtype=dtype)
    lead = torch.broadcast_shapes(trajectory.shape[:-2], initial.shape[:-1])
    trajectory = trajectory.expand(*lead, NUM_STEPS + 1, 3).reshape(-1, NUM_STEPS + 1, 3)  # [R, 41, 3]
    initial = initial.expand(*lead, len(StateIndex)).reshape(-1, len(StateIndex))  # [R, 11]
    return trajectory, initial, lead


def _simulate_rows(trajectory: Tensor, initial: Tensor) -> Tensor:
    """:func:`simulate` of checked float64 rows.

    Shapes:
        trajectory ``[R, 41, 3]``, initial ``[R, 11]``; returns ``[R, 41, 11]``.
    """
    dtype, device = trajectory.dtype, trajectory.device

    # time-major copies so that every per-step slice is contiguous
    ref_t = trajectory.permute(1, 2, 0).contiguous()  # [41, 3, R]
    ref_x, ref_y, ref_h = ref_t[:, 0], ref_t[:, 1], ref_t[:, 2]
    ref_sin, ref_cos = torch.sin(ref_h), torch.cos(ref_h)  # [41, R]
    along = ref_cos[:-1] * torch.diff(ref_x, dim=0) + ref_sin[:-1] * torch.diff(ref_y, dim=0)  # [40, R]
    operator = _velocity_operator(NUM_STEPS, device, dtype)  # [40, 40]
    velocity_t = operator.T @ along  # [40, R]
    v_ref_all = velocity_t[_lookahead_index(device)]  # [40, R]: lookahead trajectory velocity per step
    curvature_t = _curvature_time_major(ref_h, velocity_t)  # [40, R]
    moments = _curvature_moments(curvature_t)  # [5, 40, R], premultiplied by -dt and -dt^2
    poly = _lateral_polynomials(device, dtype)  # [5, 5]

    # per-step operands as lists of contiguous [R] rows (indexing inside the loop costs an op per use)
    ref_x_i, ref_y_i, ref_h_i = ref_x.unbind(0), ref_y.unbind(0), ref_h.unbind(0)
    ref_cos_i, ref_sin_i = ref_cos.unbind(0), ref_sin.unbind(0)
    v_ref_i = v_ref_all.unbind(0)
    ref_moving_i = (v_ref_all > STOPPING_VELOCITY_MPS).unbind(0)  # [40] x [R]
    moments_i = moments.unbind(1)  # [40] x [5, R] (row-contiguous views)

    x, y, h = initial[:, 0], initial[:, 1], initial[:, 2]
    v, a, delta = initial[:, 3], initial[:, 5], initial[:, 7]
    omega = initial[:, 9]
    # the loop's constants as 0-d tensors of the state's dtype and device: an op with a 0-d tensor gives the
    # same values as with a Python float and skips wrapping the float in every op
    const = _LoopConstants(*(initial.new_tensor(value) for value in _LoopConstants()))
    yaw_rate_kin = v * torch.tan(delta) / const.wheel_base  # v tan(delta) / L of the current state
    zeros = torch.zeros_like(x)
    rows = [initial]  # 41 x [R, 11]
    for i in range(NUM_STEPS):
        # tracking errors against the trajectory pose at the same index
        e_lat = (y - ref_y_i[i]) * ref_cos_i[i] - (x - ref_x_i[i]) * ref_sin_i[i]
        e_head = wrap_angle_by_rounding(h - ref_h_i[i], const.two_pi)

        # longitudinal: stopping P-controller or one-step LQR on the velocity 10 steps ahead
        moving = ref_moving_i[i] | (v > const.stopping_velocity)  # [R] bool
        a_cmd = (v - v_ref_i[i]) * torch.where(moving, const.gain_moving, const.gain_stop)

        # lateral: the 10-step composition of x_{k+1} = A_k x_k + B u + g_k, with the linearization
        # speeds u_k = v + k a dt, in closed form: Phi[0, 1], Phi[0, 2], Gamma_0, Gamma_1 are linear in
        # (v, A, v^2, v A, A^2) with A = a dt, the affine terms too with per-step curvature moments
        acc = a_cmd * const.dt
        terms = torch.stack([v, acc, v * v, v * acc, acc * acc])  # [5, R]
        phi_01, phi_12, phi_02, gamma_0, gamma_1 = (poly @ terms).unbind(0)  # 5 x [R]
        w0, w1, w2, w3, w4 = (moments_i[i] * terms).unbind(0)  # 5 x [R]
        e0 = e_lat + phi_01 * e_head + phi_02 * delta + (w2 + w3 + w4)
        e1 = wrap_angle_by_rounding(e_head + phi_12 * delta + (w0 + w1), const.two_pi)
        # one-step LQR on the composed system; the steering-angle error has weight 0 in Q_lat
        weighted_0 = gamma_0 if Q_LAT[0] == 1.0 else gamma_0 * Q_LAT[0]
        weighted_1 = gamma_1 * const.q_heading
        steer_cmd = (weighted_0 * e0 + weighted_1 * e1) / (
            weighted_0 * gamma_0 + weighted_1 * gamma_1 + const.r_lat
        )  # minus the command; the sign is folded into the steering lag below

        # kinematic bicycle with first-order lags (the old state on every right-hand side)
        a_new = (a_cmd - a) * const.accel_alpha + a
        steer_rate = (steer_cmd * const.neg_steer_alpha) * moving
        v_dt = v * const.dt_model
        x = x + v_dt * torch.cos(h)
        y = y + v_dt * torch.sin(h)
        h = principal_value_by_floor(h + yaw_rate_kin * const.dt_model, const.two_pi, const.pi)
        v = v + a_new * const.dt_model
        delta = torch.clamp(delta + steer_rate * const.dt_model, -MAX_STEERING_RAD, MAX_STEERING_RAD)
        yaw_rate_kin = v * torch.tan(delta) / const.wheel_base  # the new yaw rate, and the next heading rate
        omega_dot = (yaw_rate_kin - omega) / const.dt_model
        a, omega = a_new, yaw_rate_kin
        rows.append(torch.stack([x, y, h, v, zeros, a, zeros, delta, steer_rate, omega, omega_dot], dim=-1))
    return torch.stack(rows, dim=1)  # [R, 41, 11]


@functools.lru_cache(maxsize=16)
def _lateral_polynomials(device: torch.device, dtype: torch.dtype) -> Tensor:
    """``[5, 5]``: ``Phi[0, 1], Phi[1, 2], Phi[0, 2], Gamma_0, Gamma_1`` over ``(v, A, v^2, vA, A^2)``.

    Composing ``A_k = I + alpha_k E_01 + beta_k E_12`` (``alpha_k = dt u_k``, ``beta_k = alpha_k / L``,
    ``u_k = v + k A``) and ``Gamma <- A_k Gamma + (0, 0, dt)`` over k = 0..9 gives
    ``Phi[0, 1] = sum_k alpha_k``, ``Phi[1, 2] = Phi[0, 1] / L``, ``Phi[0, 2] = sum_{j<k} alpha_k beta_j``,
    ``Gamma_0 = sum_{j<k} alpha_k beta_j (j dt)``, ``Gamma_1 = sum_k beta_k (k dt)``, ``Gamma_2 = 10 dt``.
    """
    ks = range(HORIZON)
    pairs = [(j, k) for k in ks for j in range(k)]
    scale_q = DT_S**2 / WHEEL_BASE_M
    scale_g = DT_S**3 / WHEEL_BASE_M
    rows = [
        [DT_S * HORIZON, DT_S * sum(ks), 0.0, 0.0, 0.0],
        [DT_S * HORIZON / WHEEL_BASE_M, DT_S * sum(ks) / WHEEL_BASE_M, 0.0, 0.0, 0.0],
        [
            0.0,
            0.0,
            scale_q * len(pairs),
            scale_q * sum(j + k for j, k in pairs),
            scale_q * sum(j * k for j, k in pairs),
        ],
        [
            0.0,
            0.0,
            scale_g * sum(j for j, _ in pairs),
            scale_g * sum(j * (j + k) for j, k in pairs),
            scale_g * sum(j * j * k for j, k in pairs),
        ],
        [scale_q * sum(ks), scale_q * sum(k * k for k in ks), 0.0, 0.0, 0.0],
    ]
    return torch.tensor(rows, dtype=torch.float64).to(device=device, dtype=dtype)


@functools.lru_cache(maxsize=16)
def _lookahead_index(device: torch.device) -> Tensor:
    """``min(i + 10, 39)``: the lookahead index of the trajectory velocity at step i."""
    return torch.clamp(torch.arange(NUM_STEPS) + HORIZON, max=NUM_STEPS - 1).to(device)


@functools.lru_cache(maxsize=16)
def _moment_weights(device: torch.device, dtype: torch.dtype) -> Tensor:
    """``[5, 10]`` weights ``f(k) = 1, k, n_k, n_k k + s_k, k s_k``, n_k = 9 - k, s_k = sum_{l>k} l."""
    ks = range(HORIZON)
    n = [HORIZON - 1 - k for k in ks]
    s = [sum(range(k + 1, HORIZON)) for k in ks]
    rows = [[1.0] * HORIZON, list(map(float, ks)), n, [n[k] * k + s[k] for k in ks], [k * s[k] for k in ks]]
    # aff_1 = -dt (v m0 + A m1), aff_0 = -dt^2 (v^2 m2 + v A m3 + A^2 m4)
    scale = torch.tensor([-DT_S, -DT_S, -(DT_S**2), -(DT_S**2), -(DT_S**2)], dtype=torch.float64)
    return (scale[:, None] * torch.tensor(rows, dtype=torch.float64)).to(device=device, dtype=dtype)


def _curvature_moments(curvature_t: Tensor) -> Tensor:
    """Five weighted sums of the lookahead curvatures at every step (the lateral affine terms).

    At step i the tracker linearizes over ``kappa_{min(i + k, 39)}``, k = 0..9 (the tail padded with the
    lookahead curvature).

    Shapes:
        curvature_t ``[40, R]`` (time-major); returns ``[5, 40, R]``.
    """
    padded = torch.cat([curvature_t, curvature_t[-1:].expand(HORIZON - 1, -1)], dim=0)  # [49, R]
    windows = torch.stack([padded[k : k + NUM_STEPS] for k in range(HORIZON)])  # [10, 40, R]
    weights = _moment_weights(curvature_t.device, curvature_t.dtype)
    return (weights @ windows.reshape(HORIZON, -1)).reshape(5, NUM_STEPS, -1)

"""NAVSIM's PDM simulation: two-stage LQR tracker + kinematic bicycle model, batched over proposals.

A faithful, vectorized re-implementation of ``PDMSimulator.simulate_proposals`` (``BatchLQRTracker`` and
``BatchKinematicBicycleModel``, identical in NAVSIM v1.1 and v2.2), float64 throughout:

1. Fit a velocity profile (least squares over the 40 displacements, with NAVSIM's banded-matrix
   regularizer, which is *not* a difference operator) and a curvature profile (second least squares,
   weighted by the fitted velocities). The velocity system's normal matrix does not depend on the
   proposal (``cos^2 + sin^2 = 1``), so its inverse is computed once; the curvature systems (one per
   proposal) are solved in one batched call.
2. For each of the 40 steps: a longitudinal one-step LQR on the velocity 10 steps ahead (or a stopping
   P-controller), a lateral one-step LQR through the 10-step linearized lateral dynamics (composed as
   unrolled elementwise ops), then one explicit-Euler bicycle step with first-order lags on
   acceleration and steering.

Only the time loop is a Python loop; every other operation is over the whole ``[...]`` batch, on the
input's device. The arithmetic follows the official order of operations (e.g. the bicycle integrates
with ``TimePoint`` deltas, ``100000 us * 1e-6``), so the states agree to floating-point round-off.
"""

from __future__ import annotations

import functools
import math
from enum import IntEnum

import torch
from torch import Tensor

from explorevla_rl.scoring.trajectory import principal_value

__all__ = [
    "NUM_STEPS",
    "WHEEL_BASE_M",
    "StateIndex",
    "fit_curvature_profile",
    "fit_velocity_profile",
    "initial_state",
    "simulate",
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
        >>> s = initial_state(torch.tensor([1.0, 2.0, 0.5]), torch.tensor([5.0, 0.0]),
        ...                   torch.tensor([0.2, 0.0]), torch.tensor(0.0))
        >>> s.dtype, s.tolist()
        (torch.float64, [1.0, 2.0, 0.5, 5.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    """
    pose = torch.as_tensor(pose)
    dtype, device = torch.float64, pose.device
    parts = {
        "pose": (pose.to(dtype), 3),
        "velocity_mps": (torch.as_tensor(velocity_mps, device=device).to(dtype), 2),
        "acceleration_mps2": (torch.as_tensor(acceleration_mps2, device=device).to(dtype), 2),
    }
    for name, (value, width) in parts.items():
        if value.ndim == 0 or value.shape[-1] != width:
            raise ValueError(
                f"initial_state: {name} must have a last axis of size {width}, got {tuple(value.shape)}"
            )
    steering = torch.as_tensor(steering_rad, device=device).to(dtype)[..., None]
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
# Reference profiles (batch_lqr_utils.get_velocity_curvature_profiles_with_derivatives_from_poses)


def _integration_weights(num: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """``w = (dt, dt^2, ..., dt^2)``: column weights of both least-squares design matrices."""
    w = torch.full((num,), DT_S**2, dtype=dtype, device=device)
    w[0] = DT_S
    return w


@functools.lru_cache(maxsize=16)
def _velocity_solver(num: int, device: torch.device, dtype: torch.dtype) -> Tensor:
    """``pinv(A^T A + lambda R^T R)`` of the velocity fit; ``A^T A`` is proposal-independent.

    ``(A^T A)[j, k] = w_j w_k (M - max(j, k))`` because every displacement row pair contributes
    ``cos^2 + sin^2 = 1``. ``R`` is NAVSIM's ``_make_banded_difference_matrix`` result (its +1 band is
    overwritten): ``R[r, r + 1] = -1`` for ``r < M - 2`` and ``R[M - 3, M - 1] = +1``.
    """
    j = torch.arange(num, dtype=torch.float64)
    w = _integration_weights(num, torch.device("cpu"), torch.float64)
    ata = w[:, None] * w[None, :] * (num - torch.maximum(j[:, None], j[None, :]))
    reg = torch.zeros((num - 2, num), dtype=torch.float64)
    rows = torch.arange(num - 2)
    reg[rows, rows + 1] = -1.0
    reg[num - 3, num - 1] = 1.0
    normal = ata + JERK_PENALTY * reg.T @ reg
    return torch.linalg.pinv(normal).to(device=device, dtype=dtype)


def _profile(initial: Tensor, derivatives: Tensor) -> Tensor:
    """``initial + [0, cumsum(derivatives * dt)]``, NAVSIM's profile integration."""
    cumsum = torch.cumsum(derivatives * DT_S, dim=-1)
    return initial[..., None] + torch.nn.functional.pad(cumsum, (1, 0))


def fit_velocity_profile(reference: Tensor) -> Tensor:
    """Least-squares velocity profile of a pose sequence (initial velocity + accelerations).

    Shapes:
        reference ``[..., N, 3]``; returns ``[..., N - 1]`` (m/s at the first N - 1 poses).
    """
    d = torch.diff(reference[..., :2], dim=-2)  # [..., M, 2]
    heading = reference[..., :-1, 2]
    num = d.shape[-2]
    w = _integration_weights(num, reference.device, reference.dtype)
    along = torch.cos(heading) * d[..., 0] + torch.sin(heading) * d[..., 1]  # [..., M]
    rhs = w * torch.flip(torch.cumsum(torch.flip(along, (-1,)), dim=-1), (-1,))  # A^T y, [..., M]
    solver = _velocity_solver(num, reference.device, reference.dtype)
    z = rhs @ solver.T  # [..., M]
    return _profile(z[..., 0], z[..., 1:])


def fit_curvature_profile(reference: Tensor, velocity: Tensor) -> Tensor:
    """Least-squares curvature profile given the fitted velocities (initial curvature + rates).

    ``(C^T C)[j, k] = w_j w_k sum_{i >= max(j, k)} v_i^2``; ``Q = diag(1e-10, 1e-2, ...)``. The batched
    symmetric positive-definite systems are solved by Cholesky.

    Shapes:
        reference ``[..., N, 3]``, velocity ``[..., M]`` with ``M = N - 1``; returns ``[..., M]`` (1/m).
    """
    dtheta = torch.diff(reference[..., 2], dim=-1)
    dtheta = torch.atan2(torch.sin(dtheta), torch.cos(dtheta))  # [..., M]
    num = dtheta.shape[-1]
    device, dtype = reference.device, reference.dtype
    w = _integration_weights(num, device, dtype)
    suffix_v2 = torch.flip(torch.cumsum(torch.flip(velocity * velocity, (-1,)), dim=-1), (-1,))  # [..., M]
    idx = torch.arange(num, device=device)
    max_idx = torch.maximum(idx[:, None], idx[None, :])  # [M, M]
    normal = (w[:, None] * w[None, :]) * suffix_v2[..., max_idx]  # [..., M, M]
    diag = torch.full((num,), CURVATURE_RATE_PENALTY, dtype=dtype, device=device)
    diag[0] = INITIAL_CURVATURE_PENALTY
    normal = normal + torch.diag(diag)
    rhs = w * torch.flip(torch.cumsum(torch.flip(velocity * dtheta, (-1,)), dim=-1), (-1,))  # C^T dtheta
    lead = normal.shape[:-2]
    # rows with non-finite inputs (NaN poses) are solved as identity systems and returned as NaN, so
    # that one bad proposal neither fails the batch nor forces a host synchronisation
    finite = torch.isfinite(normal).all(dim=-1).all(dim=-1) & torch.isfinite(rhs).all(dim=-1)  # [...]
    eye = torch.eye(num, dtype=dtype, device=device)
    normal = torch.where(finite[..., None, None], normal, eye)
    chol, _ = torch.linalg.cholesky_ex(normal.reshape(-1, num, num))
    sol = torch.cholesky_solve(torch.where(finite[..., None], rhs, 0.0).reshape(-1, num, 1), chol)[..., 0]
    sol = torch.where(finite.reshape(-1, 1), sol, float("nan"))  # [R, M]
    sol = sol.reshape(*lead, num)
    return _profile(sol[..., 0], sol[..., 1:])


# --------------------------------------------------------------------------------------------------
# Simulation loop


def simulate(reference: Tensor, initial: Tensor) -> Tensor:
    """Track ``reference`` from ``initial`` with the LQR tracker and the kinematic bicycle model.

    Non-finite references propagate to non-finite states (callers flag such rows invalid).

    Shapes:
        reference ``[..., 41, 3]`` (global x_m, y_m, heading_rad at 10 Hz), initial ``[..., 11]``
        (broadcast against reference's leading dims); returns ``[..., 41, 11]`` (:class:`StateIndex`),
        row 0 = ``initial``.

    Example:
        >>> t = torch.arange(41, dtype=torch.float64) * 0.1
        >>> ref = torch.stack([5.0 * t, torch.zeros_like(t), torch.zeros_like(t)], dim=-1)
        >>> s0 = initial_state(torch.zeros(3), torch.tensor([5.0, 0.0]), torch.zeros(2), torch.tensor(0.0))
        >>> states = simulate(ref, s0)
        >>> states.shape, round(states[-1, StateIndex.X].item(), 3), round(states[-1, StateIndex.Y].item(), 9)
        (torch.Size([41, 11]), 20.0, 0.0)
    """
    if reference.ndim < 2 or reference.shape[-2:] != (NUM_STEPS + 1, 3):
        raise ValueError(
            f"simulate expects reference [..., {NUM_STEPS + 1}, 3] (x, y, heading at 10 Hz), got "
            f"{tuple(reference.shape)}; resample trajectories with scoring.trajectory.resample_to_states"
        )
    if initial.shape[-1] != len(StateIndex):
        raise ValueError(f"simulate expects initial [..., {len(StateIndex)}], got {tuple(initial.shape)}")
    if not reference.is_floating_point():
        reference = reference.double()
    dtype = torch.promote_types(reference.dtype, torch.float64)
    reference = reference.to(dtype)
    initial = initial.to(device=reference.device, dtype=dtype)
    lead = torch.broadcast_shapes(reference.shape[:-2], initial.shape[:-1])
    reference = reference.expand(*lead, NUM_STEPS + 1, 3)
    initial = initial.expand(*lead, len(StateIndex))

    velocity_profile = fit_velocity_profile(reference)  # [..., 40]
    curvature_profile = fit_curvature_profile(reference, velocity_profile)  # [..., 40]
    last = velocity_profile.shape[-1] - 1
    steps = torch.arange(NUM_STEPS, device=reference.device)
    k = torch.arange(HORIZON, device=reference.device)
    kappa_idx = torch.clamp(steps[:, None] + k[None, :], max=last)  # [40, 10]
    kappa_seq = curvature_profile[..., kappa_idx]  # [..., 40, 10]
    ref_idx = torch.clamp(steps + HORIZON, max=last)
    v_ref_all = velocity_profile[..., ref_idx]  # [..., 40]
    ref_sin, ref_cos = torch.sin(reference[..., 2]), torch.cos(reference[..., 2])

    out = reference.new_empty((*lead, NUM_STEPS + 1, len(StateIndex)))
    out[..., 0, :] = initial
    x, y, h = initial[..., 0], initial[..., 1], initial[..., 2]
    v, a, delta = initial[..., 3], initial[..., 5], initial[..., 7]
    omega = initial[..., 9]

    dt = DT_S
    lon_gain = -1.0 / (HORIZON * dt * Q_LON * (HORIZON * dt) + R_LON) * (HORIZON * dt) * Q_LON
    q0, q1, q2 = Q_LAT
    accel_alpha = DT_MODEL_S / (DT_MODEL_S + ACCEL_TIME_CONSTANT_S)
    steer_alpha = DT_MODEL_S / (DT_MODEL_S + STEERING_TIME_CONSTANT_S)

    for i in range(NUM_STEPS):
        # tracking errors against the reference pose at the same index
        dx = x - reference[..., i, 0]
        dy = y - reference[..., i, 1]
        e_lat = -dx * ref_sin[..., i] + dy * ref_cos[..., i]
        dh = h - reference[..., i, 2]
        e_head = torch.atan2(torch.sin(dh), torch.cos(dh))
        v_ref = v_ref_all[..., i]

        stop = (v_ref <= STOPPING_VELOCITY_MPS) & (v <= STOPPING_VELOCITY_MPS)
        a_cmd = torch.where(stop, -STOPPING_GAIN * (v - v_ref), lon_gain * (v - v_ref))

        # lateral: compose the 10-step linearized dynamics (upper unitriangular Phi, input Gamma, affine c)
        a_dt = a_cmd * dt
        u = v
        cum = torch.zeros_like(v)
        p = torch.zeros_like(v)
        q = torch.zeros_like(v)
        r = torch.zeros_like(v)
        g0 = torch.zeros_like(v)
        g1 = torch.zeros_like(v)
        g2 = torch.zeros_like(v)
        c0 = torch.zeros_like(v)
        c1 = torch.zeros_like(v)
        for step in range(HORIZON):
            if step > 0:
                cum = cum + a_dt
                u = v + cum
            alpha = u * dt
            beta = u * dt / WHEEL_BASE_M
            affine = -u * kappa_seq[..., i, step] * dt
            q = q + alpha * r
            p = p + alpha
            r = r + beta
            g0 = g0 + alpha * g1
            g1 = g1 + beta * g2
            g2 = g2 + dt
            c0 = c0 + alpha * c1
            c1 = c1 + affine
        e0 = e_lat + p * e_head + q * delta + c0
        e1 = e_head + r * delta + c1
        e2 = delta
        e1 = torch.atan2(torch.sin(e1), torch.cos(e1))
        e2 = torch.atan2(torch.sin(e2), torch.cos(e2))
        bq0, bq1, bq2 = g0 * q0, g1 * q1, g2 * q2
        inv = -1.0 / (bq0 * g0 + bq1 * g1 + bq2 * g2 + R_LAT)
        tail = bq0 * e0 + bq1 * e1 + bq2 * e2
        steer_rate_cmd = torch.where(stop, torch.zeros_like(v), inv * tail)

        # kinematic bicycle with first-order lags (the old state on every right-hand side)
        a_new = accel_alpha * (a_cmd - a) + a
        ideal_delta = DT_MODEL_S * steer_rate_cmd + delta
        steer_rate = (steer_alpha * (ideal_delta - delta) + delta - delta) / DT_MODEL_S
        x_new = x + v * torch.cos(h) * DT_MODEL_S
        y_new = y + v * torch.sin(h) * DT_MODEL_S
        h_new = principal_value(h + v * torch.tan(delta) / WHEEL_BASE_M * DT_MODEL_S)
        v_new = v + a_new * DT_MODEL_S
        delta_new = torch.clamp(delta + steer_rate * DT_MODEL_S, -MAX_STEERING_RAD, MAX_STEERING_RAD)
        omega_new = v_new * torch.tan(delta_new) / WHEEL_BASE_M
        omega_dot = (omega_new - omega) / DT_MODEL_S

        row = out[..., i + 1, :]
        row[..., 0] = x_new
        row[..., 1] = y_new
        row[..., 2] = h_new
        row[..., 3] = v_new
        row[..., 4] = 0.0
        row[..., 5] = a_new
        row[..., 6] = 0.0
        row[..., 7] = delta_new
        row[..., 8] = steer_rate
        row[..., 9] = omega_new
        row[..., 10] = omega_dot
        x, y, h, v, a, delta, omega = x_new, y_new, h_new, v_new, a_new, delta_new, omega_new
    return out

"""Ego-frame trajectories to the scorer's 41 global reference states (NAVSIM ``transform_trajectory``).

NAVSIM turns an agent's ``Trajectory`` (poses in the current rear-axle frame, the current pose not
included) into global ``EgoState`` knots, prepends the current ego state and resamples the resulting
``InterpolatedTrajectory`` at 10 Hz (``get_trajectory_as_array``). This module reproduces that path in
batched torch, including its integer-microsecond time handling:

* knot times are ``int(t_s * 1e6)`` with ``t_s = (j * interval + interval) + t0_s`` computed in float
  seconds (nuPlan ``_get_fixed_timesteps``), so some knots sit 1 us early;
* query times are ``np.arange(0, horizon + dt, dt) + t0_s`` converted the same way, then clipped to the
  knot span (a trajectory shorter than the horizon repeats its last pose);
* ``x`` and ``y`` are interpolated linearly (SciPy ``interp1d`` arithmetic), the heading is unwrapped over
  the knots (``np.unwrap``), interpolated and wrapped back to ``[-pi, pi)``.

The time grids depend only on ``(num_poses, interval_s, origin_time_us)`` and are built once with NumPy
(cached); everything that touches poses is torch on the input's device, in float64 at least (global
coordinates at UTM scale need it: `global_dtype`).
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
import torch
from torch import Tensor

from explorevla_rl.angles import principal_value

__all__ = [
    "global_dtype",
    "knot_times_us",
    "query_times_us",
    "relative_to_global",
    "resample_grouped",
    "resample_to_states",
    "unwrap_angles",
]

_TWO_PI = 2.0 * math.pi


def unwrap_angles(angle_rad: Tensor, dim: int = -1) -> Tensor:
    """``np.unwrap`` (period 2pi, discont pi) along ``dim``, including NumPy's boundary rule.

    A jump of exactly +pi stays +pi, a jump of exactly -pi stays -pi (NumPy keeps the sign of the raw
    difference when the wrapped one lands on -pi).

    Example:
        >>> a = torch.tensor([3.0, -3.0, 3.1], dtype=torch.float64)
        >>> unwrap_angles(a)
        tensor([3.0000, 3.2832, 3.1000], dtype=torch.float64)
    """
    diff = torch.diff(angle_rad, dim=dim)
    wrapped = principal_value(diff)
    wrapped = torch.where((wrapped == -math.pi) & (diff > 0), torch.full_like(wrapped, math.pi), wrapped)
    correction = torch.where(diff.abs() < math.pi, torch.zeros_like(diff), wrapped - diff)
    head = angle_rad.narrow(dim, 0, 1)
    tail = angle_rad.narrow(dim, 1, angle_rad.shape[dim] - 1) + torch.cumsum(correction, dim=dim)
    return torch.cat([head, tail], dim=dim)


def global_dtype(*tensors: Tensor) -> torch.dtype:
    """The dtype of global coordinates computed from ``tensors``: their promoted dtype, at least float64.

    Example:
        >>> global_dtype(torch.zeros(2, dtype=torch.float32), torch.zeros(2, dtype=torch.float32))
        torch.float64
    """
    dtype = torch.float64
    for t in tensors:
        dtype = torch.promote_types(dtype, t.dtype)
    return dtype


def relative_to_global(poses_rel: Tensor, origin: Tensor) -> Tensor:
    """Map poses given in the frame of ``origin`` to the global frame (nuPlan ``relative_to_absolute_poses``).

    ``X = x0 + cos(h0) x - sin(h0) y``, ``Y = y0 + sin(h0) x + cos(h0) y``,
    ``H = atan2(sin(h0 + h), cos(h0 + h))`` (in ``(-pi, pi]``), with the SE(2) matrix-product arithmetic.

    Global coordinates come back in float64 (or a wider input dtype): float32 holds a UTM-scale
    position (``y ~ 4.9e6`` m) only to 0.5 m, so neither the origin nor the result is ever cast down
    to the poses' dtype (float32 policy outputs included).

    Shapes:
        poses_rel: ``[..., P, 3]`` (x_m, y_m, heading_rad), origin: ``[..., 3]`` (broadcast against the
        leading dims of ``poses_rel``); returns ``[..., P, 3]``.

    Example:
        >>> origin = torch.tensor([10.0, 5.0, math.pi / 2], dtype=torch.float64)
        >>> relative_to_global(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64), origin)
        tensor([[10.0000,  6.0000,  1.5708]], dtype=torch.float64)
    """
    if poses_rel.shape[-1] != 3 or origin.shape[-1] != 3:
        raise ValueError(
            f"relative_to_global expects poses_rel [..., P, 3] and origin [..., 3], got "
            f"{tuple(poses_rel.shape)} and {tuple(origin.shape)}; the last axis must be (x, y, heading)"
        )
    dtype = global_dtype(poses_rel, origin)
    poses_rel, origin = poses_rel.to(dtype), origin.to(device=poses_rel.device, dtype=dtype)
    x0, y0, h0 = origin[..., None, 0], origin[..., None, 1], origin[..., None, 2]
    cos0, sin0 = torch.cos(h0), torch.sin(h0)
    x, y, h = poses_rel[..., 0], poses_rel[..., 1], poses_rel[..., 2]
    cos_r, sin_r = torch.cos(h), torch.sin(h)
    gx = cos0 * x - sin0 * y + x0
    gy = sin0 * x + cos0 * y + y0
    gh = torch.atan2(sin0 * cos_r + cos0 * sin_r, cos0 * cos_r - sin0 * sin_r)
    return torch.stack([gx, gy, gh], dim=-1)


@functools.lru_cache(maxsize=256)
def knot_times_us(num_poses: int, interval_s: float, origin_time_us: int) -> tuple[int, ...]:
    """Integer-microsecond times of ``[current pose] + num_poses`` knots, exactly as NAVSIM builds them.

    Example:
        >>> knot_times_us(2, 0.5, 10_000_000)
        (10000000, 10500000, 11000000)
        >>> knot_times_us(40, 0.1, 2_000_000)[21]  # (20 * 0.1 + 0.1) + 2.0 s is just below 4.1 s
        4099999
    """
    if num_poses < 1 or not interval_s > 0:
        raise ValueError(
            f"a trajectory needs num_poses >= 1 and interval_s > 0, got num_poses={num_poses}, "
            f"interval_s={interval_s}"
        )
    t0_s = origin_time_us * 1e-6
    horizon_s = num_poses * interval_s  # TrajectorySampling.time_horizon
    steps_s = np.arange(0.0, horizon_s, interval_s) + interval_s
    steps_s += t0_s
    if len(steps_s) < num_poses:
        raise ValueError(
            f"np.arange(0, {horizon_s}, {interval_s}) gives {len(steps_s)} times for {num_poses} poses; "
            "choose an interval that divides the horizon"
        )
    knots = (int(origin_time_us), *(int(t * 1e6) for t in steps_s.tolist()[:num_poses]))
    if any(b <= a for a, b in itertools.pairwise(knots)):
        raise ValueError(
            f"knot times are not strictly increasing: {knots}; interval_s={interval_s} is too small"
        )
    return knots


@functools.lru_cache(maxsize=256)
def query_times_us(num_states: int, dt_s: float, origin_time_us: int) -> tuple[int, ...]:
    """Integer-microsecond query times of the scorer grid (before clipping to the knot span).

    Example:
        >>> query_times_us(3, 0.1, 10_000_000)
        (10000000, 10100000, 10200000)
    """
    horizon_s = (num_states - 1) * dt_s  # TrajectorySampling(num_states - 1, dt_s).time_horizon
    times_s = np.arange(0.0, horizon_s + dt_s, dt_s)[:num_states]
    times_s += origin_time_us * 1e-6
    return tuple(int(t * 1e6) for t in times_s.tolist())


@functools.lru_cache(maxsize=256)
def _interp_plan(
    knots: tuple[int, ...], queries: tuple[int, ...]
) -> tuple[list[int], list[int], list[float], list[float]]:
    """SciPy ``interp1d`` (linear) bookkeeping for fixed knot and query times (after clipping)."""
    knots_arr = np.asarray(knots, dtype=np.float64)
    q = np.clip(np.asarray(queries, dtype=np.int64), knots[0], knots[-1]).astype(np.float64)
    hi = np.clip(np.searchsorted(knots_arr, q, side="left"), 1, len(knots) - 1)
    lo = hi - 1
    span = knots_arr[hi] - knots_arr[lo]
    offset = q - knots_arr[lo]
    return lo.tolist(), hi.tolist(), span.tolist(), offset.tolist()


@functools.lru_cache(maxsize=256)
def _interp_tensors(
    knots: tuple[int, ...], queries: tuple[int, ...], device: torch.device, dtype: torch.dtype
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    lo, hi, span, offset = _interp_plan(knots, queries)
    return (
        torch.tensor(lo, device=device),
        torch.tensor(hi, device=device),
        torch.tensor(span, device=device, dtype=dtype)[:, None],
        torch.tensor(offset, device=device, dtype=dtype)[:, None],
    )


def interpolate_knots(knot_poses: Tensor, knots_us: tuple[int, ...], queries_us: tuple[int, ...]) -> Tensor:
    """Poses at clipped query times: linear in x, y and the unwrapped heading, heading wrapped back.

    SciPy ``interp1d`` arithmetic: ``(y_hi - y_lo) / (t_hi - t_lo) * (t - t_lo) + y_lo`` with
    ``searchsorted(side='left')`` brackets.

    Shapes:
        knot_poses ``[..., K, 3]`` at ``knots_us``; returns ``[..., Q, 3]``.
    """
    lo, hi, span, offset = _interp_tensors(knots_us, queries_us, knot_poses.device, knot_poses.dtype)
    unwrapped = torch.cat([knot_poses[..., :2], unwrap_angles(knot_poses[..., 2], dim=-1)[..., None]], dim=-1)
    v_lo, v_hi = unwrapped.index_select(-2, lo), unwrapped.index_select(-2, hi)  # [..., Q, 3]
    out = (v_hi - v_lo) / span * offset + v_lo
    return torch.cat([out[..., :2], principal_value(out[..., 2:])], dim=-1)


def resample_to_states(
    poses_rel: Tensor,
    origin: Tensor,
    *,
    interval_s: float,
    origin_time_us: int = 10_000_000,
    num_states: int = 41,
    dt_s: float = 0.1,
) -> Tensor:
    """Global reference states the LQR tracker follows: NAVSIM's ``transform_trajectory`` + resampling.

    The poses are at ``t = interval_s * (1..P)`` in the frame of ``origin`` (the current rear-axle pose,
    which is prepended at ``t = 0``). Non-finite poses propagate as NaN (callers flag them invalid).

    Shapes:
        poses_rel: ``[..., P, 3]`` (x_m, y_m, heading_rad), origin: ``[..., 3]`` global;
        returns ``[..., num_states, 3]`` global (x_m, y_m, heading_rad in ``[-pi, pi)``).

    Example:
        >>> poses = torch.tensor([[[5.0, 0.0, 0.0], [10.0, 0.0, 0.0]]], dtype=torch.float64)
        >>> origin = torch.tensor([[100.0, 200.0, 0.0]], dtype=torch.float64)
        >>> states = resample_to_states(poses, origin, interval_s=0.5)
        >>> states.shape, states[0, 5].tolist(), states[0, -1].tolist()
        (torch.Size([1, 41, 3]), [105.0, 200.0, 0.0], [110.0, 200.0, 0.0])
    """
    if poses_rel.ndim < 2 or poses_rel.shape[-1] != 3:
        raise ValueError(
            f"resample_to_states expects poses_rel [..., P, 3] (x, y, heading), got {tuple(poses_rel.shape)}"
        )
    num_poses = poses_rel.shape[-2]
    knots = knot_times_us(num_poses, float(interval_s), int(origin_time_us))
    queries = query_times_us(int(num_states), float(dt_s), int(origin_time_us))
    dtype = global_dtype(poses_rel, origin)
    poses_rel, origin = poses_rel.to(dtype), origin.to(device=poses_rel.device, dtype=dtype)
    global_poses = relative_to_global(poses_rel, origin)  # [..., P, 3]
    lead = torch.broadcast_shapes(global_poses.shape[:-2], origin.shape[:-1])
    global_poses = global_poses.expand(*lead, num_poses, 3)
    knot_poses = torch.cat([origin.expand(*lead, 3)[..., None, :], global_poses], dim=-2)  # [..., P+1, 3]
    return interpolate_knots(knot_poses, knots, queries)


def resample_grouped(
    poses_rel: Tensor,
    origin: Tensor,
    interval_s: float | Tensor,
    origin_time_us: Tensor,
    num_poses: Tensor | None = None,
    *,
    num_states: int = 41,
) -> Tensor:
    """:func:`resample_to_states` of rows whose sampling may differ: one call per distinct
    ``(interval_s, origin_time_us, num_poses)`` (one in practice; the time grids are per group).

    A row with ``num_poses`` 0 stays at its origin. ``num_poses`` (default: all ``P``) keeps the first
    poses of each row.

    Shapes:
        poses_rel ``[n, P, 3]``, origin ``[n, 3]``, interval_s float or ``[n]``, origin_time_us int64
        ``[n]``, num_poses int64 ``[n]`` or None; returns ``[n, num_states, 3]``.

    Example:
        >>> poses = torch.tensor([[[5.0, 0.0, 0.0], [10.0, 0.0, 0.0]]], dtype=torch.float64).expand(2, 2, 3)
        >>> origin = torch.zeros(2, 3, dtype=torch.float64)
        >>> out = resample_grouped(poses, origin, 0.5, torch.tensor([0, 700_000]), torch.tensor([2, 0]))
        >>> out[0, -1].tolist(), out[1, -1].tolist()
        ([10.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    """
    n = poses_rel.shape[0]
    if num_poses is None and not isinstance(interval_s, Tensor):
        times = torch.unique(origin_time_us)
        if times.numel() == 1:  # the usual case: one call, no gather
            return resample_to_states(
                poses_rel,
                origin,
                interval_s=float(interval_s),
                origin_time_us=int(times[0]),
                num_states=num_states,
            )
    if not isinstance(interval_s, Tensor):
        interval_s = torch.full((n,), float(interval_s), dtype=torch.float64)
    if num_poses is None:
        num_poses = torch.full((n,), poses_rel.shape[-2], dtype=torch.int64)
    keys = torch.stack(
        [interval_s.double().cpu(), origin_time_us.double().cpu(), num_poses.double().cpu()], -1
    )  # [n, 3]
    out = poses_rel.new_zeros(n, num_states, 3, dtype=global_dtype(poses_rel, origin))
    for key in torch.unique(keys, dim=0):
        sel = (keys == key).all(-1).nonzero().flatten().to(poses_rel.device)
        interval, t_us, count = float(key[0]), int(key[1]), int(key[2])
        if count < 1:
            out[sel] = origin[sel, None, :].to(out.dtype)
            continue
        out[sel] = resample_to_states(
            poses_rel[sel, :count],
            origin[sel],
            interval_s=interval,
            origin_time_us=t_us,
            num_states=num_states,
        )
    return out

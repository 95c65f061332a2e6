"""Comfort sub-scores: v1 comfort (C), v2 history comfort (HC) and two-frame extended comfort (EC).

Re-implements NAVSIM's ``pdm_comfort_metrics`` on simulated state tensors (spec sections 6.8-6.10):
Savitzky-Golay filters as cached matrices, values rounded to 8 decimals (half to even, as
``np.round``) before the strict bounds (C, HC) or the RMS thresholds (EC).

Quirks kept on purpose: the yaw filters use window 5 whatever the length; v1 filters accelerations and
jerk over the whole sequence (window n) while v2 uses windows 8 and 15; v2's longitudinal acceleration is
``a_x + 1.461 (omega^2 + omega_dot)`` (NAVSIM's centre shift) while its jerk magnitude uses the rear-axle
values; the HC history drops its last sample and is treated as 0.1 s apart from the simulated states.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from explorevla_rl.angles import principal_value
from explorevla_rl.scoring.savgol import savgol, savgol_bank, time_step_s
from explorevla_rl.scoring.simulation import DT_S, StateIndex
from explorevla_rl.scoring.trajectory import unwrap_angles

__all__ = [
    "COMFORT_FLAG_NAMES",
    "comfort_v1",
    "comfort_v1_flags",
    "comfort_v2_flags",
    "extended_comfort",
    "history_comfort",
    "history_states",
]

COMFORT_FLAG_NAMES = (
    "lon_acceleration",
    "lat_acceleration",
    "jerk",
    "lon_jerk",
    "yaw_acceleration",
    "yaw_rate",
)

# bounds (strict), pdm_comfort_metrics.py
MIN_LON_ACCEL_MPS2, MAX_LON_ACCEL_MPS2 = -4.05, 2.40
MAX_ABS_LAT_ACCEL_MPS2 = 4.89
MAX_ABS_MAG_JERK_MPS3 = 8.37
MAX_ABS_LON_JERK_MPS3 = 4.13
MAX_ABS_YAW_ACCEL_RPS2 = 1.93
MAX_ABS_YAW_RATE_RPS = 0.95
# extended comfort RMS thresholds (non-strict)
EC_ACCEL_MPS2, EC_JERK_MPS3, EC_YAW_RATE_RPS, EC_YAW_ACCEL_RPS2 = 0.7, 0.5, 0.1, 0.1
# Pacifica rear axle -> box centre (VehicleParameters.rear_axle_to_center)
REAR_AXLE_TO_CENTER_M = (4.049 + 1.127) / 2 - 1.127
HISTORY_STEP_US = int(DT_S * 1e6)


def round8(x: Tensor) -> Tensor:
    """``np.round(x, 8)``: ``nearbyint(x * 1e8) / 1e8`` (half to even), the same arithmetic as NumPy."""
    return torch.round(x, decimals=8)


def phase_unwrap(heading_rad: Tensor) -> Tensor:
    """NAVSIM's ``_phase_unwrap``: ``h - 2 pi cumsum(round(diff(h) / 2 pi))`` along the last axis."""
    two_pi = 2.0 * math.pi
    steps = torch.round(torch.diff(heading_rad, dim=-1) / two_pi)
    adjust = torch.nn.functional.pad(torch.cumsum(steps, dim=-1), (1, 0))
    return heading_rad - two_pi * adjust


_LOW = (
    MIN_LON_ACCEL_MPS2,
    -MAX_ABS_LAT_ACCEL_MPS2,
    -MAX_ABS_MAG_JERK_MPS3,
    -MAX_ABS_LON_JERK_MPS3,
    -MAX_ABS_YAW_ACCEL_RPS2,
    -MAX_ABS_YAW_RATE_RPS,
)
_HIGH = (
    MAX_LON_ACCEL_MPS2,
    MAX_ABS_LAT_ACCEL_MPS2,
    MAX_ABS_MAG_JERK_MPS3,
    MAX_ABS_LON_JERK_MPS3,
    MAX_ABS_YAW_ACCEL_RPS2,
    MAX_ABS_YAW_RATE_RPS,
)


def _bounds_flags(signals: Tensor) -> Tensor:
    """Strict bounds at every step: ``signals [..., 6, n]`` (flag order) -> bool ``[..., 6]``."""
    low = signals.new_tensor(_LOW)[:, None]
    high = signals.new_tensor(_HIGH)[:, None]
    return ((signals > low) & (signals < high)).all(dim=-1)


def _yaw_signals(heading_rad: Tensor, *, yaw_accel_polyorder: int) -> Tensor:
    """``R8`` yaw acceleration and yaw rate (window 5) of ``heading [..., n]`` -> ``[..., 2, n]``."""
    delta = time_step_s(heading_rad.shape[-1])
    specs = ((5, yaw_accel_polyorder, 2), (5, 2, 1))
    return round8(savgol_bank(phase_unwrap(heading_rad), specs, delta=delta))


def _check_states(states: Tensor, name: str) -> None:
    if states.ndim < 2 or states.shape[-1] != len(StateIndex):
        raise ValueError(
            f"{name} must be [..., T, {len(StateIndex)}] simulated states, got {tuple(states.shape)}"
        )


def _v1_flags(ax: Tensor, ay: Tensor, heading_rad: Tensor) -> Tensor:
    n = ax.shape[-1]
    delta = time_step_s(n)
    whole = round8(savgol(torch.stack([ax, ay], dim=-2), n, 2))  # [..., 2, n]: lon, lat acceleration
    smooth = round8(savgol(torch.stack([torch.hypot(ax, ay), ax], dim=-2), 8, 2))  # |a|, a_x (window 8)
    jerks = round8(savgol(smooth, n, 2, deriv=1, delta=delta))  # [..., 2, n]: jerk, lon jerk
    yaw = _yaw_signals(heading_rad, yaw_accel_polyorder=3)  # [..., 2, n]: yaw acc, yaw rate
    return _bounds_flags(torch.cat([whole, jerks, yaw], dim=-2))


def _v2_flags(ax: Tensor, ay: Tensor, omega: Tensor, omega_dot: Tensor, heading_rad: Tensor) -> Tensor:
    n = ax.shape[-1]
    delta = time_step_s(n)
    ax_center = ax + REAR_AXLE_TO_CENTER_M * omega**2 + REAR_AXLE_TO_CENTER_M * omega_dot
    smooth = round8(savgol(torch.stack([ax_center, ay, torch.hypot(ax, ay)], dim=-2), 8, 2))  # [..., 3, n]
    jerks = round8(savgol(smooth[..., [2, 0], :], 15, 2, deriv=1, delta=delta))  # jerk, lon jerk
    yaw = _yaw_signals(heading_rad, yaw_accel_polyorder=3)
    return _bounds_flags(torch.cat([smooth[..., :2, :], jerks, yaw], dim=-2))


def comfort_v1_flags(states: Tensor) -> Tensor:
    """The six NAVSIM v1.1 ``ego_is_comfortable`` flags (pass = True), in :data:`COMFORT_FLAG_NAMES` order.

    v1 filters accelerations and jerk with a window of the whole length ``n`` (41): jerk is the
    derivative of one quadratic fit.

    Shapes:
        states ``[..., T, 11]`` (T = 41 in the scorer); returns bool ``[..., 6]``.
    """
    _check_states(states, "states")
    return _v1_flags(
        states[..., StateIndex.ACCELERATION_X],
        states[..., StateIndex.ACCELERATION_Y],
        states[..., StateIndex.HEADING],
    )


def comfort_v1(states: Tensor) -> Tensor:
    """v1 comfort flags (alias of :func:`comfort_v1_flags`); ``.all(-1)`` is the C sub-score.

    Shapes:
        states ``[..., 41, 11]``; returns bool ``[..., 6]`` (lon-acc, lat-acc, jerk, lon-jerk, yaw-acc,
        yaw-rate pass flags).

    Example:
        >>> states = torch.zeros(2, 41, 11, dtype=torch.float64)
        >>> states[1, :, StateIndex.ACCELERATION_X] = -5.0  # harder than -4.05 m/s^2
        >>> comfort_v1(states).tolist()
        [[True, True, True, True, True, True], [False, True, True, True, True, True]]
    """
    return comfort_v1_flags(states)


def comfort_v2_flags(states: Tensor) -> Tensor:
    """The six NAVSIM v2 ``ego_is_comfortable`` flags (windows 8 / 15 / 5, centre-shifted a_x).

    Shapes:
        states ``[..., T, 11]``; returns bool ``[..., 6]``.
    """
    _check_states(states, "states")
    return _v2_flags(*(states[..., idx] for idx in _V2_COLUMNS))


_V2_COLUMNS = (
    StateIndex.ACCELERATION_X,
    StateIndex.ACCELERATION_Y,
    StateIndex.ANGULAR_VELOCITY,
    StateIndex.ANGULAR_ACCELERATION,
    StateIndex.HEADING,
)


# --------------------------------------------------------------------------------------------------
# v2 history comfort


def history_states(
    ego_time_us: Tensor, ego_pose: Tensor, ego_velocity_mps: Tensor, ego_acceleration_mps2: Tensor
) -> tuple[Tensor, Tensor]:
    """The logged ego history NAVSIM prepends for HC, sampled every 0.1 s with its last sample dropped.

    Sample times are ``start + m * 100000 us`` for every time before the last logged state, minus the
    last one (14 samples for states exactly 0.5 s apart: t0 - 1.5 ... t0 - 0.2 s; timestamp jitter can
    give 15). Poses, velocities and accelerations are interpolated linearly (heading unwrapped);
    steering, steering rate, yaw rate and yaw acceleration are 0. Rows with fewer samples than the
    longest are padded at the end (zeros) and marked invalid.

    Shapes:
        ego_time_us ``[..., K]`` int64 (increasing), ego_pose ``[..., K, 3]``, ego_velocity_mps and
        ego_acceleration_mps2 ``[..., K, 2]`` (body frame); returns states ``[..., H, 11]`` and valid
        ``[..., H]`` bool, H = the longest history in the batch.

    Example:
        >>> t_us = torch.tensor([8_500_000, 9_000_000, 9_500_000, 10_000_000])
        >>> pose = torch.stack([torch.arange(4.0) * 5.0, torch.zeros(4), torch.zeros(4)], -1).double()
        >>> states, valid = history_states(t_us, pose, torch.zeros(4, 2), torch.zeros(4, 2))
        >>> states.shape, int(valid.sum()), states[-1, 0].item()
        (torch.Size([14, 11]), 14, 13.0)
    """
    if ego_time_us.ndim < 1 or ego_time_us.shape[-1] < 2:
        raise ValueError(
            f"ego_time_us must be [..., K] with K >= 2 logged states, got {tuple(ego_time_us.shape)}"
        )
    k = ego_time_us.shape[-1]
    for name, value, width in (
        ("ego_pose", ego_pose, 3),
        ("ego_velocity_mps", ego_velocity_mps, 2),
        ("ego_acceleration_mps2", ego_acceleration_mps2, 2),
    ):
        if value.ndim < 2 or value.shape[-2:] != (k, width):
            raise ValueError(
                f"{name} must be [..., {k}, {width}] to match ego_time_us, got {tuple(value.shape)}"
            )
    if ego_time_us.is_floating_point():
        raise ValueError("ego_time_us must be an integer tensor of microseconds (int64)")
    device = ego_pose.device
    dtype = torch.float64
    t_us = ego_time_us.to(device=device, dtype=torch.int64)
    lead = torch.broadcast_shapes(t_us.shape[:-1], ego_pose.shape[:-2], ego_velocity_mps.shape[:-2])
    t_us = t_us.expand(*lead, k)
    start, end = t_us[..., 0], t_us[..., -1]
    if bool((end <= start).any()):
        raise ValueError("ego_time_us must increase: the last logged state must be later than the first")
    num_samples = torch.div(end - start + HISTORY_STEP_US - 1, HISTORY_STEP_US, rounding_mode="floor") - 1
    horizon = int(num_samples.max())
    m = torch.arange(horizon, device=device)
    query = start[..., None] + HISTORY_STEP_US * m  # [..., H]
    valid = m < num_samples[..., None]
    query = torch.minimum(query, end[..., None])  # padding rows: clipped (then zeroed)
    hi = torch.searchsorted(t_us.contiguous(), query.contiguous(), side="left").clamp(1, k - 1)
    lo = hi - 1
    t_f = t_us.to(dtype)
    q_f = query.to(dtype)
    t_lo, t_hi = torch.gather(t_f, -1, lo), torch.gather(t_f, -1, hi)
    span, offset = t_hi - t_lo, q_f - t_lo

    linear = torch.cat(
        [
            ego_pose[..., :2].to(dtype).expand(*lead, k, 2),
            ego_velocity_mps.to(device=device, dtype=dtype).expand(*lead, k, 2),
            ego_acceleration_mps2.to(device=device, dtype=dtype).expand(*lead, k, 2),
        ],
        dim=-1,
    )  # [..., K, 6]
    idx_lo = lo[..., None].expand(*lead, horizon, 6)
    idx_hi = hi[..., None].expand(*lead, horizon, 6)
    y_lo, y_hi = torch.gather(linear, -2, idx_lo), torch.gather(linear, -2, idx_hi)
    lin = (y_hi - y_lo) / span[..., None] * offset[..., None] + y_lo  # [..., H, 6]
    heading = unwrap_angles(ego_pose[..., 2].to(dtype).expand(*lead, k), dim=-1)
    h_lo, h_hi = torch.gather(heading, -1, lo), torch.gather(heading, -1, hi)
    ang = principal_value((h_hi - h_lo) / span * offset + h_lo)

    states = torch.zeros((*lead, horizon, len(StateIndex)), dtype=dtype, device=device)
    states[..., [StateIndex.X, StateIndex.Y]] = lin[..., 0:2]
    states[..., StateIndex.HEADING] = ang
    states[..., [StateIndex.VELOCITY_X, StateIndex.VELOCITY_Y]] = lin[..., 2:4]
    states[..., [StateIndex.ACCELERATION_X, StateIndex.ACCELERATION_Y]] = lin[..., 4:6]
    states = torch.where(valid[..., None], states, 0.0)
    return states, valid


def history_comfort(history: Tensor, history_valid: Tensor, states: Tensor) -> Tensor:
    """v2 history comfort HC: the six v2 comfort checks over ``[valid history] + 41 simulated states``.

    Rows with different history lengths get their own filter matrices (one group per length).

    Shapes:
        history ``[..., H, 11]``, history_valid ``[..., H]`` (valid samples first), states
        ``[..., 41, 11]`` (leading dims broadcast); returns bool ``[...]``.

    Example:
        >>> t_us = torch.tensor([8_500_000, 9_000_000, 9_500_000, 10_000_000])
        >>> pose = torch.stack([torch.arange(4.0) * 5.0, torch.zeros(4), torch.zeros(4)], -1).double()
        >>> hist, valid = history_states(t_us, pose, torch.tensor([[10.0, 0.0]] * 4), torch.zeros(4, 2))
        >>> sim = torch.zeros(2, 41, 11, dtype=torch.float64)
        >>> sim[:, :, StateIndex.X] = 15.0 + torch.arange(41) * 1.0
        >>> sim[1, 20:, StateIndex.ACCELERATION_X] = -9.0
        >>> history_comfort(hist, valid, sim).tolist()
        [True, False]
    """
    _check_states(history, "history")
    _check_states(states, "states")
    if history_valid.shape != history.shape[:-1]:
        raise ValueError(
            f"history_valid must be [..., H] = {tuple(history.shape[:-1])}, got {tuple(history_valid.shape)}"
        )
    horizon, num = history.shape[-2], states.shape[-2]
    lead = torch.broadcast_shapes(history.shape[:-2], states.shape[:-2])
    # only the five signals the checks read, flattened to rows: [R, H] and [R, 41] each
    hist_signals = [
        history[..., idx].to(states.dtype).expand(*lead, horizon).reshape(-1, horizon) for idx in _V2_COLUMNS
    ]
    sim_signals = [states[..., idx].expand(*lead, num).reshape(-1, num) for idx in _V2_COLUMNS]
    counts = history_valid.expand(*lead, horizon).reshape(-1, horizon).sum(dim=-1)  # [R]
    distinct = torch.unique(counts).tolist()
    if len(distinct) == 1:  # the usual case: one history length for the whole batch
        count = distinct[0]
        seq = [torch.cat([hs[:, :count], ss], dim=-1) for hs, ss in zip(hist_signals, sim_signals)]
        return _v2_flags(*seq).all(dim=-1).reshape(lead)
    out = torch.zeros(counts.shape, dtype=torch.bool, device=states.device)
    for count in distinct:
        rows = (counts == count).nonzero(as_tuple=True)[0]
        seq = [torch.cat([hs[rows, :count], ss[rows]], dim=-1) for hs, ss in zip(hist_signals, sim_signals)]
        out[rows] = _v2_flags(*seq).all(dim=-1)
    return out.reshape(lead)


# --------------------------------------------------------------------------------------------------
# v2 two-frame extended comfort


def _ec_features(hypot_accel: Tensor, heading_rad: Tensor) -> Tensor:
    """``[..., 4, n]``: acceleration magnitude, jerk, yaw rate, yaw acceleration (all ``R8``)."""
    delta = time_step_s(hypot_accel.shape[-1])
    accel = round8(savgol(hypot_accel, 8, 2))
    jerk = round8(savgol(accel, 15, 2, deriv=1, delta=delta))
    yaw_accel, yaw_rate = _yaw_signals(heading_rad, yaw_accel_polyorder=2).unbind(dim=-2)
    return torch.stack([accel, jerk, yaw_rate, yaw_accel], dim=-2)


def extended_comfort(states: Tensor, prev_states: Tensor, *, overlap: int = 5) -> Tensor:
    """v2 two-frame extended comfort EC: do the overlapping parts of two consecutive plans agree?

    ``states[..., :T - overlap]`` (current frame) and ``prev_states[..., overlap:]`` (the frame
    ``overlap`` steps earlier) cover the same absolute times; EC is True iff the RMS differences of
    acceleration magnitude, jerk, yaw rate and yaw acceleration are within 0.7, 0.5, 0.1 and 0.1.

    Shapes:
        states, prev_states ``[..., T, 11]`` (T = 41; leading dims broadcast); returns bool ``[...]``.

    Example:
        >>> s = torch.zeros(3, 41, 11, dtype=torch.float64)
        >>> prev = s.clone()
        >>> prev[1, :, StateIndex.ACCELERATION_X] = 0.5  # small steady offset: still comfortable
        >>> prev[2, :, StateIndex.ACCELERATION_X] = 2.0  # 2 m/s^2 apart: not
        >>> extended_comfort(s, prev).tolist()
        [True, True, False]
    """
    _check_states(states, "states")
    _check_states(prev_states, "prev_states")
    num = states.shape[-2]
    if prev_states.shape[-2] != num or not 0 < overlap < num:
        raise ValueError(
            f"extended_comfort needs states and prev_states of the same length T and 0 < overlap < T, got "
            f"{tuple(states.shape)}, {tuple(prev_states.shape)}, overlap={overlap}"
        )
    lead = torch.broadcast_shapes(states.shape[:-2], prev_states.shape[:-2])
    seg = num - overlap
    current = states[..., :seg, :]
    previous = prev_states[..., overlap:, :].to(states.dtype)

    def pair(idx: int) -> Tensor:  # [2, ..., T - overlap]: one signal of both segments
        return torch.stack([current[..., idx].expand(*lead, seg), previous[..., idx].expand(*lead, seg)])

    hypot_accel = torch.hypot(pair(StateIndex.ACCELERATION_X), pair(StateIndex.ACCELERATION_Y))
    features = _ec_features(hypot_accel, pair(StateIndex.HEADING))  # [2, ..., 4, n]
    rms = torch.sqrt(torch.mean((features[0] - features[1]) ** 2, dim=-1))  # [..., 4]
    limits = rms.new_tensor((EC_ACCEL_MPS2, EC_JERK_MPS3, EC_YAW_RATE_RPS, EC_YAW_ACCEL_RPS2))
    return (rms <= limits).all(dim=-1)

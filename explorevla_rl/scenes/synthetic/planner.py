"""An IDM planner along a path: follows a speed limit (anticipating curves), brakes for obstacles in its
corridor (predicted 2 s ahead, as a driver who sees them coming) and for red lights, with bounded jerk.

Used for the expert, the reference (PDM-Closed stand-in) trajectory and the vehicles at intersections.

Example:
    >>> import numpy as np
    >>> from explorevla_rl.scenes.synthetic.geometry import integrate_curvature
    >>> from explorevla_rl.scenes.synthetic.planner import IDMParams, plan_idm
    >>> path = integrate_curvature(np.zeros(3), lengths_m=[200.0], curvatures=[(0.0, 0.0)]).resample(0.5)
    >>> plan = plan_idm(path, s0_m=10.0, v0_mps=5.0, speed_limit_mps=np.full(len(path.s), 10.0),
    ...                 params=IDMParams())
    >>> plan.v_mps.shape, bool(plan.v_mps[-1] > 5.0), bool((np.diff(plan.s_m) >= 0).all())
    ((51,), True, True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from explorevla_rl import schema
from explorevla_rl.scenes.synthetic.geometry import EGO_FRONT_M, Path

DT_S = schema.CONTEXT_INTERVAL_S
NUM_FRAMES = schema.NUM_CONTEXT_FRAMES
PREDICT_FRAMES = 20  # obstacles entering the corridor within 2 s are braked for
AMBER_FRAMES = 20  # a light turning red within 2 s is braked for when the stop is comfortable


@dataclass(frozen=True)
class IDMParams:
    """IDM constants (``speed_factor`` scales the speed limit).

    Example:
        >>> IDMParams(speed_factor=0.9).headway_s
        1.5
    """

    a_max_mps2: float = 1.5
    b_comf_mps2: float = 2.0
    headway_s: float = 1.5
    min_gap_m: float = 2.5
    exponent: float = 4.0
    speed_factor: float = 1.0
    jerk_up_mps3: float = 2.5
    jerk_down_mps3: float = 6.0
    a_min_mps2: float = -3.2
    front_m: float = EGO_FRONT_M  # reference point (rear axle) to front bumper
    commit_decel_mps2: float = 3.0  # a light needing more than this to stop is driven through


@dataclass
class Obstacles:
    """Obstacles projected on a path, per 10 Hz frame.

    Shapes:
        s_m [K, T] (rear face arc length), v_mps [K, T] (speed along the path), active bool [K, T]

    Example:
        >>> Obstacles.empty().active.shape
        (0, 51)
    """

    s_m: np.ndarray
    v_mps: np.ndarray
    active: np.ndarray

    @classmethod
    def empty(cls) -> Obstacles:
        z = np.zeros((0, NUM_FRAMES))
        return cls(s_m=z, v_mps=z, active=z.astype(bool))


@dataclass
class Plan:
    """A 1-D plan along a path at 10 Hz (frame 0 = t0).

    Shapes:
        s_m, v_mps, a_mps2 [51]; ran_light: whether a red light was ignored (too late to stop)

    Example:
        >>> z = np.zeros(51)
        >>> Plan(s_m=z, v_mps=z, a_mps2=z).ran_light
        False
    """

    s_m: np.ndarray
    v_mps: np.ndarray
    a_mps2: np.ndarray
    ran_light: bool = False


def anticipated_speed(path: Path, speed_limit_mps: np.ndarray, *, decel_mps2: float) -> np.ndarray:
    """Speed at each path vertex from which every later limit is reachable at ``decel_mps2``."""
    v = speed_limit_mps.astype(np.float64).copy()
    ds = np.diff(path.s)
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * decel_mps2 * ds[i]))
    return v


def corridor_obstacles(path: Path, corners: np.ndarray, velocity_mps: np.ndarray, present: np.ndarray, *,
                       half_width_m: float, predict_frames: int = PREDICT_FRAMES) -> Obstacles:
    """Which boxes are in the path's corridor, now or within ``predict_frames``.

    Shapes:
        corners [A, T, 4, 2], velocity_mps [A, T, 2], present [A, T] -> Obstacles [A, T]
    """
    A, T = present.shape
    if A == 0:
        return Obstacles.empty()
    s, lat = path.project(corners.reshape(-1, 2))
    s = s.reshape(A, T, 4)
    lat = lat.reshape(A, T, 4)
    near = (np.abs(lat).min(-1) < 12.0) & (s.min(-1) > 0.0) & (s.max(-1) < path.length_m)
    occ = present & near & (lat.min(-1) < half_width_m) & (lat.max(-1) > -half_width_m)
    # predicted: occupied at any frame in [t, t + predict_frames]
    pad = np.concatenate([occ, np.zeros((A, predict_frames), dtype=bool)], axis=1)
    windows = np.lib.stride_tricks.sliding_window_view(pad, predict_frames + 1, axis=1)[:, :T]
    active = present & windows.any(-1)
    s_rear = s.min(-1)
    _, h = path.interp(s_rear)
    v_along = velocity_mps[..., 0] * np.cos(h) + velocity_mps[..., 1] * np.sin(h)
    # an obstacle that is only predicted to enter counts as standing where it will enter
    v_along = np.where(occ, v_along, np.minimum(v_along, 0.0))
    return Obstacles(s_m=s_rear, v_mps=v_along, active=active)


def plan_idm(path: Path, *, s0_m: float, v0_mps: float, speed_limit_mps: np.ndarray, params: IDMParams,
             a0_mps2: float | None = None, obstacles: Obstacles | None = None,
             stop_line_m: float | None = None, red: np.ndarray | None = None,
             num_frames: int = NUM_FRAMES) -> Plan:
    """Simulate IDM along ``path`` for ``num_frames`` frames of 0.1 s.

    Args:
        s0_m, v0_mps, a0_mps2: initial arc length, speed and acceleration (``None``: IDM's own value).
        speed_limit_mps: ``[n]`` on ``path.s``.
        obstacles: boxes in the corridor (`corridor_obstacles`).
        stop_line_m, red: a stop line on the path and its light state ``[num_frames]`` bool.
    """
    p = params
    v_target = anticipated_speed(path, speed_limit_mps * p.speed_factor, decel_mps2=1.2)
    obstacles = obstacles if obstacles is not None else Obstacles.empty()
    light_state = "watch" if stop_line_m is not None and red is not None else "none"
    if light_state == "watch":
        pad = np.concatenate([red, np.repeat(red[-1:], AMBER_FRAMES)])
        red_soon = np.lib.stride_tricks.sliding_window_view(pad, AMBER_FRAMES + 1)[:num_frames].any(-1)
    s, v = float(s0_m), float(v0_mps)
    a = None if a0_mps2 is None else float(a0_mps2)
    out_s, out_v, out_a = np.zeros(num_frames), np.zeros(num_frames), np.zeros(num_frames)
    ran_light = False
    for k in range(num_frames):
        v_des = max(float(np.interp(s, path.s, v_target)), 0.5)
        acc = p.a_max_mps2 * (1.0 - (v / v_des) ** p.exponent)
        gaps, dvs = [], []
        if obstacles.active.shape[0]:
            act = obstacles.active[:, k] & (obstacles.s_m[:, k] > s + p.front_m - 1.0)
            if act.any():
                gaps.extend((obstacles.s_m[act, k] - s - p.front_m).tolist())
                dvs.extend((v - obstacles.v_mps[act, k]).tolist())
        if light_state == "watch" and red_soon[k] and s + p.front_m < stop_line_m:
            gap = stop_line_m - s - p.front_m
            needed = v * v / (2.0 * max(gap - p.min_gap_m, 0.1))
            if needed >= p.commit_decel_mps2 and v > 1.0:
                light_state = "committed"  # too late to stop comfortably: drive through
                ran_light = True
            else:
                gaps.append(gap)
                dvs.append(v)
        if gaps:
            i = int(np.argmin(gaps))
            gap, dv = max(gaps[i], 0.1), dvs[i]
            brake_term = v * dv / (2 * np.sqrt(p.a_max_mps2 * p.b_comf_mps2))
            s_star = p.min_gap_m + max(0.0, v * p.headway_s + brake_term)
            acc -= p.a_max_mps2 * (s_star / gap) ** 2
        acc = float(np.clip(acc, p.a_min_mps2, p.a_max_mps2))
        if a is None:
            a = acc
        else:
            a = a + float(np.clip(acc - a, -p.jerk_down_mps3 * DT_S, p.jerk_up_mps3 * DT_S))
        if v <= 0.0 and a < 0.0:
            a = 0.0
        out_s[k], out_v[k], out_a[k] = s, v, a
        v_new = max(0.0, v + a * DT_S)
        s += 0.5 * (v + v_new) * DT_S
        v = v_new
    if ran_light and red is not None and stop_line_m is not None:
        ran_light = bool((red & (out_s + p.front_m > stop_line_m)).any())
    return Plan(s_m=out_s, v_mps=out_v, a_mps2=out_a, ran_light=ran_light)


def plan_poses(path: Path, plan: Plan) -> np.ndarray:
    """Rear-axle / centre poses ``[T, 3]`` of a plan along its path."""
    xy, h = path.interp(plan.s_m)
    return np.concatenate([xy, h[:, None]], axis=-1)

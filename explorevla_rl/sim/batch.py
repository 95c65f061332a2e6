"""Scenarios as padded torch tensors: what the batched world steps read, one row per scenario.

Example:
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> from explorevla_rl.sim.batch import collate_scenarios
    >>> batch = collate_scenarios([build_scenario(seed=s, road_type="merge", duration_s=2.0) for s in (1, 2)])
    >>> batch.agent_pose.shape[0], batch.agent_pose.shape[2], batch.agent_pose.dtype
    (2, 71, torch.float64)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from explorevla_rl import schema
from explorevla_rl.scoring import area_polygons
from explorevla_rl.scoring.polyline import PolylineIndex
from explorevla_rl.sim.scenario import Scenario

__all__ = ["FlatPaths", "ScenarioBatch", "collate_scenarios"]

_PROJECT_GROUP = 8  # route segments per group of the progress projection (as the scorer's)


@dataclass
class ScenarioBatch:
    """Padded tensors of S scenarios (global frame, float64; ``origin`` is each scenario's ego start,
    the scorer's local frame for the map metrics).

    Shapes:
        t0_us int64 [S]; origin [S, 2]; agent_class int64 [S, A] (-1 pad); agent_size_m [S, A, 3];
        agent_valid bool [S, A]; agent_pose [S, A, T, 3]; agent_velocity_mps [S, A, T, 2];
        agent_present bool [S, A, T]; mover_agent int64 [S, M] (-1 pad), mover_valid bool [S, M];
        paths `FlatPaths` (every mover's path and every route, for `functional.path_interp`), mover_path /
        route_path their (first, last, offset, length) ``[S, M]`` / ``[S]`` each; mover_s_m /
        mover_speed_mps / mover_lateral_m / mover_lateral_rate_mps [S, M, T]; mover_plan_pose [S, M, T, 3],
        mover_plan_velocity_mps [S, M, T, 2], mover_plan_present bool [S, M, T] (the plans' boxes);
        mover_stop_s_m [S, M] (NaN: none); mover_light_group int64 [S, M] (-1: none); group_red bool
        [S, 2, T]; route_local [S, C, 2], route_valid bool [S, C] (local frame); route_length_m (the
        expert's progress), speed_limit_mps, ego_s0_m [S]; polygons `area_polygons.PolygonSet` (local
        frame), polygon_layer int64 [S, Q] (-1 pad), polygon_on_route bool [S, Q]; ego_* [S, 4, ...] the
        logged ego history

    Example:
        >>> from explorevla_rl.sim.builder import build_scenario
        >>> batch = collate_scenarios([build_scenario(seed=9, road_type="curve", duration_s=1.0)])
        >>> batch.num_frames, batch.route_length_m.shape, batch.paths.key.dtype
        (61, torch.Size([1]), torch.float64)
    """

    t0_us: Tensor
    origin: Tensor
    agent_class: Tensor
    agent_size_m: Tensor
    agent_valid: Tensor
    agent_pose: Tensor
    agent_velocity_mps: Tensor
    agent_present: Tensor
    mover_agent: Tensor
    mover_valid: Tensor
    paths: FlatPaths
    mover_path: tuple[Tensor, Tensor, Tensor, Tensor]
    route_path: tuple[Tensor, Tensor, Tensor, Tensor]
    mover_s_m: Tensor
    mover_speed_mps: Tensor
    mover_lateral_m: Tensor
    mover_lateral_rate_mps: Tensor
    mover_plan_pose: Tensor
    mover_plan_velocity_mps: Tensor
    mover_plan_present: Tensor
    mover_stop_s_m: Tensor
    mover_light_group: Tensor
    group_red: Tensor
    route_local: Tensor
    route_valid: Tensor
    route_index: PolylineIndex
    route_length_m: Tensor
    speed_limit_mps: Tensor
    ego_s0_m: Tensor
    polygons: area_polygons.PolygonSet
    polygon_layer: Tensor
    polygon_on_route: Tensor
    ego_pose: Tensor
    ego_velocity_mps: Tensor
    ego_acceleration_mps2: Tensor
    ego_steering_rad: Tensor
    command: Tensor

    @property
    def num_frames(self) -> int:
        return int(self.agent_pose.shape[2])


def _pad_stack(
    arrays: Sequence[np.ndarray], shape: tuple[int, ...], fill: float | int | bool, dtype: np.dtype
) -> np.ndarray:
    out = np.full((len(arrays), *shape), fill, dtype=dtype)
    for i, a in enumerate(arrays):
        out[(i, *tuple(slice(0, n) for n in a.shape))] = a
    return out


@dataclass
class FlatPaths:
    """Polylines stored one after the other (the layout `functional.path_interp` reads).

    Shapes:
        key [N] (arc length plus the polyline's offset, strictly increasing), xy [N, 2], heading [N]

    Example:
        >>> import numpy as np
        >>> line = (np.array([[0.0, 0.0], [10.0, 0.0]]), np.zeros(2), np.array([0.0, 10.0]))
        >>> paths, index = FlatPaths.build([line, line])
        >>> paths.key.tolist(), index[2].tolist()  # the second polyline starts 1 m after the first ends
        ([0.0, 10.0, 11.0, 21.0], [0.0, 11.0])
    """

    key: Tensor
    xy: Tensor
    heading: Tensor

    @classmethod
    def build(
        cls,
        polylines: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
        *,
        device: torch.device | str | None = None,
    ) -> tuple[FlatPaths, tuple[Tensor, ...]]:
        """From ``(xy [n, 2], heading [n], s [n])`` triples; also returns each one's (first, last, offset,
        length) as tensors ``[P]``."""
        keys, xys, hs, first, last, offset, length = [], [], [], [], [], [], []
        start, base = 0, 0.0
        for xy, h, s in polylines:
            n = len(s)
            keys.append(np.asarray(s, dtype=np.float64) - s[0] + base)
            xys.append(xy)
            hs.append(h)
            first.append(start)
            last.append(start + n - 1)
            offset.append(base)
            length.append(float(s[-1] - s[0]))
            start += n
            base += length[-1] + 1.0
        f64 = torch.float64
        paths = cls(
            key=torch.as_tensor(np.concatenate(keys), dtype=f64, device=device),
            xy=torch.as_tensor(np.concatenate(xys), dtype=f64, device=device),
            heading=torch.as_tensor(np.concatenate(hs), dtype=f64, device=device),
        )
        index = (
            torch.as_tensor(first, device=device),
            torch.as_tensor(last, device=device),
            torch.as_tensor(offset, dtype=f64, device=device),
            torch.as_tensor(length, dtype=f64, device=device),
        )
        return paths, index


def collate_scenarios(
    scenarios: Sequence[Scenario], *, device: torch.device | str | None = None
) -> ScenarioBatch:
    """Stack scenarios into one padded `ScenarioBatch` on ``device`` (they must share their duration)."""
    if not scenarios:
        raise ValueError("collate_scenarios needs at least one scenario")
    frames = {sc.num_frames for sc in scenarios}
    if len(frames) != 1:
        raise ValueError(
            f"scenarios of different durations cannot share a batch (frames {sorted(frames)}); "
            "build them with one duration_s"
        )
    T = frames.pop()
    S = len(scenarios)
    A = max(max(sc.num_agents for sc in scenarios), 1)
    M = max(max(len(sc.mover_index) for sc in scenarios), 1)
    f64 = np.float64
    origin = np.stack([sc.ego_pose[-1, :2] for sc in scenarios])
    agent_class = _pad_stack([sc.agent_class for sc in scenarios], (A,), -1, np.int64)
    mover_agent = _pad_stack([sc.mover_index for sc in scenarios], (M,), -1, np.int64)
    lateral_rate = [
        np.gradient(sc.mover_lateral_m, DT, axis=-1) if sc.mover_lateral_m.shape[0] else sc.mover_lateral_m
        for sc in scenarios
    ]
    # every route, then every mover's path (a padding mover reads its scenario's route)
    polylines = [(sc.route_xy, sc.route_heading_rad, sc.route_s_m) for sc in scenarios]
    mover_id = np.zeros((S, M), dtype=np.int64)
    for i, sc in enumerate(scenarios):
        mover_id[i] = i
        for m, triple in enumerate(zip(sc.mover_path_xy, sc.mover_path_heading_rad, sc.mover_path_s_m)):
            mover_id[i, m] = len(polylines)
            polylines.append(triple)
    paths, (p_first, p_last, p_offset, p_length) = FlatPaths.build(polylines, device=device)
    mover_id_t = torch.as_tensor(mover_id, device=device)
    route_id = torch.arange(S, device=device)
    group_red = np.zeros((S, 2, T), dtype=bool)
    for i, sc in enumerate(scenarios):
        for g in (0, 1):
            hit = sc.light_group == g
            if hit.any():
                group_red[i, g] = sc.light_red[hit][0]
    C = max(len(sc.route_xy) for sc in scenarios)
    route = _pad_stack([sc.route_xy - sc.ego_pose[-1, :2] for sc in scenarios], (C, 2), 0.0, f64)
    route_valid = _pad_stack([np.ones(len(sc.route_xy), dtype=bool) for sc in scenarios], (C,), False, bool)
    for i, sc in enumerate(scenarios):
        route[i, len(sc.route_xy) :] = route[i, len(sc.route_xy) - 1]
    Q = max(len(sc.polygons) for sc in scenarios)
    V = max(len(p) for sc in scenarios for p in sc.polygons)
    poly = np.zeros((S, Q, V, 2))
    num_vertices = np.zeros((S, Q), dtype=np.int64)
    for i, sc in enumerate(scenarios):
        for q, ring in enumerate(sc.polygons):
            poly[i, q, : len(ring)] = ring
            poly[i, q, len(ring) :] = ring[-1]
            num_vertices[i, q] = len(ring)
    layer = _pad_stack([sc.polygon_layer for sc in scenarios], (Q,), -1, np.int64)
    on_route = _pad_stack([sc.polygon_on_route for sc in scenarios], (Q,), False, bool)

    def t(x: np.ndarray, dtype: torch.dtype | None = None) -> Tensor:
        return torch.as_tensor(x, dtype=dtype, device=device)

    origin_t = t(origin, torch.float64)
    route_t, route_valid_t = t(route, torch.float64), t(route_valid)
    valid_poly = t(layer) >= 0
    return ScenarioBatch(
        t0_us=t(np.array([sc.t0_us for sc in scenarios], dtype=np.int64)),
        origin=origin_t,
        agent_class=t(agent_class),
        agent_size_m=t(_pad_stack([sc.agent_size_m for sc in scenarios], (A, 3), 1.0, f64)),
        agent_valid=t(agent_class) >= 0,
        agent_pose=t(_pad_stack([sc.agent_pose for sc in scenarios], (A, T, 3), 0.0, f64)),
        agent_velocity_mps=t(_pad_stack([sc.agent_velocity_mps for sc in scenarios], (A, T, 2), 0.0, f64)),
        agent_present=t(_pad_stack([sc.agent_present for sc in scenarios], (A, T), False, bool)),
        mover_agent=t(mover_agent),
        mover_valid=t(mover_agent) >= 0,
        paths=paths,
        mover_path=tuple(x[mover_id_t] for x in (p_first, p_last, p_offset, p_length)),
        route_path=tuple(x[route_id] for x in (p_first, p_last, p_offset, p_length)),
        mover_s_m=t(_pad_stack([sc.mover_s_m for sc in scenarios], (M, T), 0.0, f64)),
        mover_speed_mps=t(_pad_stack([sc.mover_speed_mps for sc in scenarios], (M, T), 0.0, f64)),
        mover_lateral_m=t(_pad_stack([sc.mover_lateral_m for sc in scenarios], (M, T), 0.0, f64)),
        mover_lateral_rate_mps=t(_pad_stack(lateral_rate, (M, T), 0.0, f64)),
        mover_plan_pose=t(_pad_stack([sc.mover_plan_pose for sc in scenarios], (M, T, 3), 0.0, f64)),
        mover_plan_velocity_mps=t(
            _pad_stack([sc.mover_plan_velocity_mps for sc in scenarios], (M, T, 2), 0.0, f64)
        ),
        mover_plan_present=t(_pad_stack([sc.mover_plan_present for sc in scenarios], (M, T), False, bool)),
        mover_stop_s_m=t(_pad_stack([sc.mover_stop_s_m for sc in scenarios], (M,), np.nan, f64)),
        mover_light_group=t(_pad_stack([sc.mover_light_group for sc in scenarios], (M,), -1, np.int64)),
        group_red=t(group_red),
        route_local=route_t,
        route_valid=route_valid_t,
        route_index=PolylineIndex.build(route_t, route_valid_t, _PROJECT_GROUP),
        route_length_m=t(np.array([sc.route_length_m for sc in scenarios]), torch.float64),
        speed_limit_mps=t(np.array([sc.speed_limit_mps for sc in scenarios]), torch.float64),
        ego_s0_m=t(np.array([sc.ego_s0_m for sc in scenarios]), torch.float64),
        polygons=area_polygons.PolygonSet.build(
            t(poly, torch.float64), t(num_vertices), valid_poly, origin=origin_t
        ),
        polygon_layer=t(layer),
        polygon_on_route=t(on_route),
        ego_pose=t(np.stack([sc.ego_pose for sc in scenarios]), torch.float64),
        ego_velocity_mps=t(np.stack([sc.ego_velocity_mps for sc in scenarios]), torch.float64),
        ego_acceleration_mps2=t(np.stack([sc.ego_acceleration_mps2 for sc in scenarios]), torch.float64),
        ego_steering_rad=t(np.stack([sc.ego_steering_rad for sc in scenarios]), torch.float64),
        command=t(np.array([sc.command for sc in scenarios], dtype=np.int64)),
    )


DT = schema.CONTEXT_INTERVAL_S

"""Small closed-loop scenarios shared by the sim tests (built once per test session)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from explorevla_rl import schema
from explorevla_rl.scenes.synthetic.geometry import apply_se2
from explorevla_rl.sim.builder import build_scenario
from explorevla_rl.sim.scenario import Scenario

SEEDS = {"straight": 11, "curve": 12, "intersection": 13, "merge": 14}


@functools.cache
def scenario(road_type: str = "straight", seed: int | None = None, duration_s: float = 2.0) -> Scenario:
    return build_scenario(
        seed=SEEDS[road_type] if seed is None else seed, road_type=road_type, duration_s=duration_s
    )


def _fresh(sc: Scenario, **changes) -> Scenario:
    """A copy with changed fields and no cached derived data (the render maps of the map are kept)."""
    info = {k: v for k, v in sc.info.items() if k == "_render_maps"}
    return dataclasses.replace(sc, info=info, **changes)


def stopped_ego(sc: Scenario) -> Scenario:
    """The scenario with the ego standing at its start (speed, acceleration 0)."""
    return _fresh(
        sc,
        ego_velocity_mps=np.zeros_like(sc.ego_velocity_mps),
        ego_acceleration_mps2=np.zeros_like(sc.ego_acceleration_mps2),
    )


def on_route(sc: Scenario, s_m: np.ndarray) -> np.ndarray:
    """Global poses ``[T, 3]`` at arc lengths ``s_m`` along the ego's route (its lane centre)."""
    xy, h = sc.road.route.interp(s_m)
    return np.concatenate([apply_se2(sc.placement, xy), (h + sc.placement[2])[:, None]], -1)


def with_one_agent(
    sc: Scenario,
    *,
    start_m: float,
    speed_mps: float,
    cls: int = int(schema.AgentClass.VEHICLE),
    mover: bool = True,
) -> Scenario:
    """Only one agent: a 4.5 x 2 m box on the ego's lane, its centre ``start_m`` from the ego's rear axle,
    at a constant ``speed_mps`` (a mover that reactive mode simulates, unless ``mover=False``)."""
    T = sc.num_frames
    s = sc.ego_s0_m + start_m + speed_mps * np.arange(T) * schema.CONTEXT_INTERVAL_S
    pose = on_route(sc, s)[None]
    vel = speed_mps * np.stack([np.cos(pose[..., 2]), np.sin(pose[..., 2])], -1)
    present = np.ones((1, T), dtype=bool)
    route = sc.road.route
    movers = dict(
        mover_index=np.zeros(0, np.int64),
        mover_path_xy=[],
        mover_path_heading_rad=[],
        mover_path_s_m=[],
        mover_s_m=np.zeros((0, T)),
        mover_speed_mps=np.zeros((0, T)),
        mover_lateral_m=np.zeros((0, T)),
        mover_plan_pose=np.zeros((0, T, 3)),
        mover_plan_velocity_mps=np.zeros((0, T, 2)),
        mover_plan_present=np.zeros((0, T), bool),
        mover_stop_s_m=np.zeros(0),
        mover_light_group=np.zeros(0, np.int64),
    )
    if mover:
        movers = dict(
            mover_index=np.zeros(1, np.int64),
            mover_path_xy=[apply_se2(sc.placement, route.xy)],
            mover_path_heading_rad=[route.heading + sc.placement[2]],
            mover_path_s_m=[route.s.copy()],
            mover_s_m=s[None],
            mover_speed_mps=np.full((1, T), speed_mps),
            mover_lateral_m=np.zeros((1, T)),
            mover_plan_pose=pose.copy(),
            mover_plan_velocity_mps=vel.copy(),
            mover_plan_present=present.copy(),
            mover_stop_s_m=np.full(1, np.nan),
            mover_light_group=np.full(1, -1, np.int64),
        )
    return _fresh(
        sc,
        agent_class=np.array([cls]),
        agent_size_m=np.array([[4.5, 2.0, 1.6]]),
        agent_pose=pose,
        agent_velocity_mps=vel,
        agent_present=present,
        agent_roles=["test"],
        **movers,
    )

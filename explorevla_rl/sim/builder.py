"""`build_scenario`: a synthetic scene rebuilt as a closed-loop world that runs on for a whole episode.

`build_scenario` rebuilds the scene of a seed exactly as `scenes generate` logged it (the same road, ego
start, agents and lights; `scenes.synthetic.world.build_world`), then makes it long enough to drive in:

* the road reaches far enough for the episode (the same road from the same random draws, with longer
  straights and arms, `scenes.synthetic.roads.build_road(lookahead_m=...)`);
* every agent's planned motion (its *plan*) runs for the episode plus the planner's 5 s horizon (the same
  agents from the same draws, `spawn_agents(num_frames=...)`); its first 51 frames are the logged
  scene's agents (to a few millimetres on curves, where the longer lanes are resampled; a pedestrian
  crossing a curve up to 6 cm);
* the lights run their phase cycle on (`sim.lights.extend_schedule`);
* the world's expert drives the whole episode (the same IDM as the scene's expert, against the plans):
  its progress is the route the ego is asked to complete;
* the *log* non-reactive agents replay is what the agents did around that expert: the reactive agent
  model (`sim.agents`) run with the expert as the ego (`sim.log.react_to_expert`), as other drivers in a
  real log reacted to the logged driver. Reactive agents follow the plans and react to the policy's ego.

Everything is numpy (float64); `sim.world.ClosedLoopWorld` batches scenarios into torch tensors.

Example:
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> sc = build_scenario(seed=3, road_type="straight", duration_s=4.0)
    >>> sc.num_frames, sc.agent_pose.shape[1] == sc.num_frames, sc.route_length_m > 10.0
    (91, True, True)
"""

from __future__ import annotations

import numpy as np

from explorevla_rl import schema
from explorevla_rl.angles import wrap_angle
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.scenes.synthetic.agents import Agent, spawn_agents
from explorevla_rl.scenes.synthetic.geometry import apply_se2, box_corners
from explorevla_rl.scenes.synthetic.planner import Obstacles, Plan, corridor_obstacles, plan_idm
from explorevla_rl.scenes.synthetic.roads import LOOKAHEAD_M, ROAD_TYPES, RoadMap, build_road
from explorevla_rl.scenes.synthetic.world import CORRIDOR_HALF_WIDTH_M, build_world, scene_from_world
from explorevla_rl.sim.lights import extend_schedule
from explorevla_rl.sim.log import react_to_expert
from explorevla_rl.sim.scenario import DT_S, PLAN_HORIZON_S, Scenario, horizon_frames

__all__ = ["build_scenario"]

_ROAD_SPEED_MPS = 25.0  # road length added per second of episode
_SAME_START_M = 1e-6  # the rebuilt road's route must meet the logged one at the ego's start
_SAME_AGENTS_M = 0.25  # ... and its agents the logged ones over the first seconds (a pedestrian crossing a
# curve starts from sidewalk points that the longer, resampled sidewalks move: up to 6.3 cm in 325 scenes)
_MOVER_CLASSES = (schema.AgentClass.VEHICLE, schema.AgentClass.BICYCLE)


def _to_global(g: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return apply_se2(g, xy)


def _rotate(g: np.ndarray, v: np.ndarray) -> np.ndarray:
    c, s = np.cos(g[2]), np.sin(g[2])
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def _obstacles(road: RoadMap, agents: list[Agent], num_frames: int) -> Obstacles:
    if not agents:
        z = np.zeros((0, num_frames))
        return Obstacles(s_m=z, v_mps=z, active=z.astype(bool))
    pose = np.stack([a.pose for a in agents])  # [A, T, 3]
    size = np.stack([a.size_m for a in agents])  # [A, 3]
    corners = box_corners(pose[..., :2], pose[..., 2], size[:, None, 0], size[:, None, 1])  # [A, T, 4, 2]
    velocity = np.stack([a.velocity_mps for a in agents])
    present = np.stack([a.present for a in agents])
    return corridor_obstacles(road.route, corners, velocity, present, half_width_m=CORRIDOR_HALF_WIDTH_M)


def _check_same_world(logged: dict, road: RoadMap, agents: list[Agent], seed: int) -> None:
    """The rebuilt road and agents must be the logged ones (internal consistency; raises when not)."""
    s = logged["road"].ego_s_m + np.linspace(-30.0, 30.0, 7)
    a_xy, _ = logged["road"].route.interp(s)
    b_xy, _ = road.route.interp(s)
    if abs(logged["road"].ego_s_m - road.ego_s_m) > _SAME_START_M or np.abs(a_xy - b_xy).max() > 1e-3:
        raise RuntimeError(
            f"seed {seed}: the extended road does not contain the logged road at the ego's start"
        )
    for old, new in zip(logged["agents"], agents):
        frames = 31  # intersection vehicles look 2 s ahead at their light, which may change after 5 s
        if (
            old.role != new.role
            or np.abs(old.pose[:frames, :2] - new.pose[:frames, :2]).max() > _SAME_AGENTS_M
        ):
            raise RuntimeError(
                f"seed {seed}: agent {old.role!r} of the extended world differs from the logged one"
            )


def build_scenario(
    *,
    seed: int,
    road_type: str,
    duration_s: float = 15.0,
    split: str = "test",
    log_name: str | None = None,
    timestamp_us: int | None = None,
    token: str | None = None,
    index: int = -1,
) -> Scenario:
    """Rebuild the synthetic scene of ``seed`` as a closed-loop world of ``duration_s`` seconds.

    ``log_name``, ``timestamp_us`` and ``token`` are the logged scene's (as `plans_of_dataset` recovers
    them); left ``None`` they default as in `generate_scene`.
    """
    if road_type not in ROAD_TYPES:
        raise ValueError(f"unknown road_type {road_type!r}; choose one of {ROAD_TYPES}")
    if not 0.0 < duration_s <= 60.0:
        raise ValueError(f"duration_s={duration_s} must be in (0, 60] seconds")
    logged = build_world(seed=seed, road_type=road_type)
    scene, g = scene_from_world(
        logged,
        seed=seed,
        image_hw=(1, 1),
        split=split,
        log_name=log_name,
        timestamp_us=timestamp_us,
        token=token,
    )
    T = horizon_frames(duration_s)
    road = build_road(
        road_type,
        np.random.default_rng(seed),
        lookahead_m=LOOKAHEAD_M + _ROAD_SPEED_MPS * (duration_s + PLAN_HORIZON_S),
    )
    world_rng = np.random.default_rng([seed, 0x5C1])  # the closed-loop world's own draws
    red_groups = None
    if logged["red_by_group"] is not None:
        red_groups = extend_schedule(
            logged["light_kind"], logged["red_by_group"], num_frames=T, rng=world_rng
        )
    spawned = spawn_agents(
        road,
        np.random.default_rng(logged["agent_seed"]),
        ego_v_mps=logged["v0"],
        red_by_group=red_groups,
        num_frames=T,
    )
    agents = [spawned[a.spawn_index] for a in logged["agents"]]
    _check_same_world(logged, road, agents, seed)
    stop = road.ego_stop
    expert = plan_idm(
        road.route,
        s0_m=road.ego_s_m,
        v0_mps=logged["v0"],
        a0_mps2=logged["a0"],
        speed_limit_mps=road.speed_limit_mps,
        params=logged["expert_params"],
        obstacles=_obstacles(road, agents, T),
        stop_line_m=stop[0] if stop else None,
        red=red_groups[stop[1]] if stop and red_groups is not None else None,
        num_frames=T,
    )
    return react_to_expert(
        _assemble(seed, road_type, duration_s, scene, g, road, agents, red_groups, expert, logged, index)
    )


def _expert_pose(g: np.ndarray, road: RoadMap, expert: Plan) -> np.ndarray:
    """The expert's rear-axle poses ``[T, 3]`` (global) along the route."""
    xy, h = road.route.interp(expert.s_m)
    return np.concatenate([_to_global(g, xy), (h + g[2])[:, None]], -1)


def _assemble(
    seed: int,
    road_type: str,
    duration_s: float,
    scene: Scene,
    g: np.ndarray,
    road: RoadMap,
    agents: list[Agent],
    red_groups: np.ndarray | None,
    expert: Plan,
    logged: dict,
    index: int,
) -> Scenario:
    T = expert.s_m.shape[0]
    A = len(agents)
    pose = np.zeros((A, T, 3))
    vel = np.zeros((A, T, 2))
    for i, a in enumerate(agents):
        pose[i, :, :2] = _to_global(g, a.pose[:, :2])
        pose[i, :, 2] = wrap_angle(a.pose[:, 2] + g[2])
        vel[i] = _rotate(g, a.velocity_mps)
    present = np.stack([a.present for a in agents]) if A else np.zeros((0, T), dtype=bool)
    lights = road.lights
    light_group = np.array([grp for _, grp in lights], dtype=np.int64)
    light_red = red_groups[light_group] if lights else np.zeros((0, T), dtype=bool)
    lanes = {id(lane.path): lane for lane in road.agent_lanes}
    movers = [i for i, a in enumerate(agents) if a.path is not None and a.cls in _MOVER_CLASSES]
    stop_s, stop_group = [], []
    for i in movers:
        lane = lanes.get(id(agents[i].path))
        has_light = lane is not None and lane.stop_s_m is not None and lane.light is not None
        stop_s.append(lane.stop_s_m if has_light else np.nan)
        stop_group.append(lights[lane.light][1] if has_light else -1)
    frames_done = round(duration_s / DT_S)
    limit = float(road.speed_limit_mps.max())
    return Scenario(
        token=str(scene.token),
        seed=int(seed),
        road_type=road_type,
        split=str(scene.data_split),
        log_name=str(scene.log_name),
        duration_s=float(duration_s),
        t0_us=int(scene.timestamp_us),
        placement=g,
        road=road,
        scene=scene,
        expert_params=logged["expert_params"],
        ego_pose=scene.ego_pose.numpy(),
        ego_velocity_mps=scene.ego_velocity_mps.numpy(),
        ego_acceleration_mps2=scene.ego_acceleration_mps2.numpy(),
        ego_steering_rad=scene.ego_steering_rad.numpy(),
        ego_time_us=scene.ego_time_us.numpy(),
        polygons=[_to_global(g, p.ring) for p in road.polygons],
        polygon_layer=np.array([int(p.layer) for p in road.polygons], dtype=np.int64),
        polygon_on_route=np.array([p.on_route for p in road.polygons], dtype=bool),
        light_polygon_index=np.array([i for i, _ in lights], dtype=np.int64),
        light_group=light_group,
        light_red=light_red,
        ego_stop=road.ego_stop,
        route_xy=_to_global(g, road.route.xy),
        route_heading_rad=road.route.heading + g[2],
        route_s_m=road.route.s.copy(),
        ego_s0_m=float(road.ego_s_m),
        speed_limit_mps=limit,
        agent_class=np.array([int(a.cls) for a in agents], dtype=np.int64),
        agent_size_m=np.stack([a.size_m for a in agents]) if A else np.zeros((0, 3)),
        agent_pose=pose,
        agent_velocity_mps=vel,
        agent_present=present,
        agent_roles=[a.role for a in agents],
        mover_index=np.array(movers, dtype=np.int64),
        mover_path_xy=[_to_global(g, agents[i].path.xy) for i in movers],
        mover_path_heading_rad=[agents[i].path.heading + g[2] for i in movers],
        mover_path_s_m=[agents[i].path.s.copy() for i in movers],
        mover_s_m=np.stack([agents[i].s_m for i in movers]) if movers else np.zeros((0, T)),
        mover_speed_mps=np.stack([agents[i].speed_mps for i in movers]) if movers else np.zeros((0, T)),
        mover_lateral_m=np.stack([agents[i].lateral_m for i in movers]) if movers else np.zeros((0, T)),
        mover_plan_pose=pose[movers],
        mover_plan_velocity_mps=vel[movers],
        mover_plan_present=present[movers],
        mover_stop_s_m=np.array(stop_s, dtype=np.float64),
        mover_light_group=np.array(stop_group, dtype=np.int64),
        expert_s_m=expert.s_m,
        expert_v_mps=expert.v_mps,
        expert_pose=_expert_pose(g, road, expert),
        route_length_m=float(expert.s_m[frames_done] - expert.s_m[0]),
        index=index,
        info={"light_kind": logged["light_kind"], "v0_mps": logged["v0"], "a0_mps2": logged["a0"]},
    )

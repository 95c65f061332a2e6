"""Agents of the synthetic world: lead, same-direction, cut-in, oncoming and crossing vehicles,
pedestrians (on sidewalks and crossing), cyclists, parked cars, cones and barriers.

Every agent moves along a path of the `RoadMap` (lane centres, sidewalks, intersection movements) with a
speed profile; vehicles at intersections obey their traffic light through the same IDM as the ego. Poses
are box centres in the road frame at the 51 frames of 0.1 s (any number with ``num_frames``: the closed-loop
world asks for 20 s), velocities are their time derivative. Moving agents keep their path and planned
motion along it (`Agent.path`, ``s_m``, ``speed_mps``, ``lateral_m``), which the closed-loop world drives on.

Example:
    >>> import numpy as np
    >>> from explorevla_rl.scenes.synthetic.roads import build_road
    >>> from explorevla_rl.scenes.synthetic.agents import spawn_agents
    >>> rng = np.random.default_rng(1)
    >>> road = build_road("straight", rng)
    >>> agents = spawn_agents(road, rng, ego_v_mps=8.0, red_by_group=None)
    >>> all(a.pose.shape == (51, 3) for a in agents)
    True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from explorevla_rl.angles import wrap_angle
from explorevla_rl.scenes.synthetic.geometry import EGO_FRONT_M, Path, smoothstep
from explorevla_rl.scenes.synthetic.planner import DT_S, NUM_FRAMES, IDMParams, plan_idm
from explorevla_rl.scenes.synthetic.roads import AgentLane, RoadMap, curve_speed_limit
from explorevla_rl.schema import AgentClass


def _times(num_frames: int) -> np.ndarray:
    return np.arange(num_frames) * DT_S


@dataclass
class Agent:
    """One tracked or static object.

    Moving agents also carry the path they follow and their planned motion along it (arc length, speed and
    lateral offset to the left of the path, per frame); static ones have ``path=None``. ``spawn_index`` is
    the agent's position in `spawn_agents`' list (the same agent whatever the number of frames).

    Shapes:
        size_m [3] (length, width, height); pose [T, 3] (box centre); velocity_mps [T, 2]; present [T];
        s_m, speed_mps, lateral_m [T] (T = 51 frames of 0.1 s unless asked otherwise)

    Example:
        >>> import numpy as np
        >>> a = static(np.array([5.0, 1.0]), 0.0, cls=AgentClass.TRAFFIC_CONE,
        ...            size_m=np.array([0.4, 0.4, 0.7]), role="closure")
        >>> a.pose.shape, bool(a.present.all()), float(np.abs(a.velocity_mps).max())
        ((51, 3), True, 0.0)
    """

    cls: AgentClass
    size_m: np.ndarray
    pose: np.ndarray
    velocity_mps: np.ndarray
    present: np.ndarray
    role: str
    path: Path | None = None
    s_m: np.ndarray | None = None
    speed_mps: np.ndarray | None = None
    lateral_m: np.ndarray | None = None
    spawn_index: int = -1


def _size(rng: np.random.Generator, cls: AgentClass) -> np.ndarray:
    if cls == AgentClass.VEHICLE:
        return np.array([rng.uniform(4.2, 5.2), rng.uniform(1.8, 2.1), rng.uniform(1.5, 1.9)])
    if cls == AgentClass.PEDESTRIAN:
        return np.array([rng.uniform(0.5, 0.7), rng.uniform(0.5, 0.7), rng.uniform(1.6, 1.9)])
    if cls == AgentClass.BICYCLE:
        return np.array([1.8, 0.7, 1.7])
    if cls == AgentClass.TRAFFIC_CONE:
        return np.array([0.4, 0.4, 0.7])
    return np.array([2.0, 0.5, 1.0])  # barrier


def along_path(path: Path, s0_m: float, speed_mps: np.ndarray | float, *, cls: AgentClass,
               size_m: np.ndarray, role: str, lateral_m: np.ndarray | float = 0.0,
               num_frames: int = NUM_FRAMES) -> Agent:
    """An agent moving along ``path`` from ``s0_m`` at ``speed_mps`` (scalar or [T], may be negative)."""
    v = np.broadcast_to(np.asarray(speed_mps, dtype=np.float64), (num_frames,))
    s = s0_m + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT_S)])
    return _agent_from_s(path, s, v, cls=cls, size_m=size_m, role=role, lateral_m=lateral_m)


def _agent_from_s(path: Path, s: np.ndarray, v: np.ndarray, *, cls: AgentClass, size_m: np.ndarray,
                  role: str, lateral_m: np.ndarray | float = 0.0) -> Agent:
    lat = np.broadcast_to(np.asarray(lateral_m, dtype=np.float64), s.shape)
    xy, h = path.interp(s)
    xy = xy + lat[:, None] * np.stack([-np.sin(h), np.cos(h)], axis=-1)
    dlat = np.gradient(lat, DT_S)
    heading = h + np.arctan2(dlat, np.maximum(np.abs(v), 0.5)) * np.sign(np.where(v == 0, 1.0, v))
    heading = np.where(v < 0, heading + np.pi, heading)
    vel = np.gradient(xy, DT_S, axis=0)
    vel = np.where(np.abs(v)[:, None] < 1e-9, 0.0, vel)
    present = (s >= 0.0) & (s <= path.length_m)
    pose = np.concatenate([xy, wrap_angle(heading)[:, None]], axis=-1)
    return Agent(cls=cls, size_m=np.asarray(size_m, dtype=np.float64), pose=pose, velocity_mps=vel,
                 present=present, role=role, path=path, s_m=s, speed_mps=np.array(v, dtype=np.float64),
                 lateral_m=np.array(lat, dtype=np.float64))


def static(xy: np.ndarray, heading: float, *, cls: AgentClass, size_m: np.ndarray, role: str,
           num_frames: int = NUM_FRAMES) -> Agent:
    pose = np.tile(np.array([xy[0], xy[1], heading]), (num_frames, 1))
    return Agent(cls=cls, size_m=size_m, pose=pose, velocity_mps=np.zeros((num_frames, 2)),
                 present=np.ones(num_frames, dtype=bool), role=role)


def _lane_s(path: Path, xy: np.ndarray) -> float:
    return float(path.project(xy[None])[0][0])


# --------------------------------------------------------------------------------------------------
def _corridor_agents(road: RoadMap, rng: np.random.Generator, ego_v: float, num_frames: int) -> list[Agent]:
    agents: list[Agent] = []
    t_s = _times(num_frames)
    T = num_frames
    ego_xy = road.route.interp(np.array([road.ego_s_m]))[0][0]
    limit = float(road.speed_limit_mps.max())
    lanes = [ln for ln in road.agent_lanes if ln.kind in ("lane", "ramp")]
    ego_lane = road.agent_lanes[road.ego_lane_index]
    veh = AgentClass.VEHICLE
    # lead vehicle in the ego's lane
    if rng.random() < 0.65:
        size = _size(rng, veh)
        gap = rng.uniform(8.0, 45.0)
        s_lead = road.ego_s_m + EGO_FRONT_M + gap + size[0] / 2
        mode = rng.choice(["cruise", "brake", "stopped"], p=[0.6, 0.25, 0.15])
        v_lead = min(ego_v * rng.uniform(0.5, 1.1), limit) if mode != "stopped" else 0.0
        speed = np.full(T, v_lead)
        if mode == "brake":
            t_b, dec = rng.uniform(0.5, 2.5), rng.uniform(1.0, 2.5)
            speed = np.maximum(0.0, v_lead - dec * np.clip(t_s - t_b, 0.0, None))
        agents.append(along_path(road.route, s_lead, speed, cls=veh, size_m=size, role=f"lead_{mode}",
                                 num_frames=T))
    # vehicles in the other same-direction lanes, and cut-ins from the adjacent lanes
    for lane in lanes:
        if lane is ego_lane:
            continue
        s_ego = _lane_s(lane.path, ego_xy)
        adjacent = abs(lane.lane_index - ego_lane.lane_index) == 1 and lane.kind == "lane"
        if adjacent and rng.random() < 0.35 and ego_lane.kind == "lane":
            size = _size(rng, veh)
            shift = (lane.lane_index - ego_lane.lane_index) * road.lane_width_m
            t_c, dur = rng.uniform(0.3, 2.0), rng.uniform(2.0, 3.5)
            lat = shift * smoothstep((t_s - t_c) / dur)
            s0 = s_ego + EGO_FRONT_M + rng.uniform(6.0, 22.0) + size[0] / 2
            agents.append(along_path(lane.path, s0, ego_v * rng.uniform(0.7, 1.0), cls=veh, size_m=size,
                                     role="cut_in", lateral_m=lat, num_frames=T))
        for _ in range(int(rng.integers(0, 3))):
            size = _size(rng, veh)
            agents.append(along_path(lane.path, s_ego + rng.uniform(-30.0, 70.0),
                                     limit * rng.uniform(0.6, 1.0),
                                     cls=veh, size_m=size, role="same_direction", num_frames=T))
    # a merging vehicle on the ramp ahead of the ego (when the ego is on the main road)
    if road.road_type == "merge" and not road.info["on_ramp"]:
        ramp = next(ln for ln in road.agent_lanes if ln.kind == "ramp")
        s_ego = _lane_s(ramp.path, ego_xy)
        size = _size(rng, veh)
        agents.append(along_path(ramp.path, s_ego + rng.uniform(8.0, 30.0), ego_v * rng.uniform(0.7, 1.0),
                                 cls=veh, size_m=size, role="merging", num_frames=T))
    # oncoming traffic
    for lane in (ln for ln in road.agent_lanes if ln.kind == "oncoming"):
        s_ego = _lane_s(lane.path, ego_xy)
        for _ in range(int(rng.integers(0, 3))):
            size = _size(rng, veh)
            agents.append(along_path(lane.path, s_ego + rng.uniform(-20.0, 120.0),
                                     limit * rng.uniform(0.7, 1.0),
                                     cls=veh, size_m=size, role="oncoming", num_frames=T))
    # cyclist on the right of the rightmost lane
    right = max((ln for ln in road.agent_lanes if ln.kind == "lane"), key=lambda ln: ln.lane_index)
    if rng.random() < 0.3:
        s_ego = _lane_s(right.path, ego_xy)
        agents.append(along_path(right.path, s_ego + rng.uniform(-15.0, 50.0), rng.uniform(3.5, 6.0),
                                 cls=AgentClass.BICYCLE, size_m=_size(rng, AgentClass.BICYCLE),
                                 role="cyclist",
                                 lateral_m=-(road.lane_width_m / 2 - 0.6), num_frames=T))
    _pedestrians(road, rng, ego_xy, agents, T)
    # parked cars
    for lane in (ln for ln in road.agent_lanes if ln.kind == "parking"):
        s_ego = _lane_s(lane.path, ego_xy)
        for s in np.sort(rng.uniform(s_ego - 40.0, s_ego + 100.0, size=int(rng.integers(1, 6)))):
            size = _size(rng, AgentClass.VEHICLE)
            size[1] = min(size[1], 1.9)
            xy, h = lane.path.interp(np.array([s]))
            agents.append(static(xy[0], float(h[0]), cls=veh, size_m=size, role="parked", num_frames=T))
    # a lane closure (cones and a barrier) in a lane that is not the ego's, or barriers by the road
    if rng.random() < 0.35:
        choices = [ln for ln in road.agent_lanes if ln.kind in ("lane", "oncoming") and ln is not ego_lane]
        if choices and road.road_type != "curve":
            lane = choices[int(rng.integers(len(choices)))]
            s0 = _lane_s(lane.path, ego_xy) + rng.uniform(15.0, 70.0)
            n = int(rng.integers(4, 8))
            for i in range(n):
                cls = AgentClass.BARRIER if i == 0 else AgentClass.TRAFFIC_CONE
                xy, h = lane.path.interp(np.array([s0 + 3.0 * i]))
                agents.append(static(xy[0], float(h[0]) + np.pi / 2 * (cls == AgentClass.BARRIER), cls=cls,
                                     size_m=_size(rng, cls), role="closure", num_frames=T))
        else:
            walk = next(ln for ln in road.agent_lanes if ln.kind == "sidewalk")
            s0 = _lane_s(walk.path, ego_xy) + rng.uniform(0.0, 60.0)
            for i in range(int(rng.integers(2, 5))):
                xy, h = walk.path.interp(np.array([s0 + 2.2 * i]))
                agents.append(static(xy[0] + 0.5 * np.array([np.sin(h[0]), -np.cos(h[0])]), float(h[0]),
                                     cls=AgentClass.BARRIER, size_m=_size(rng, AgentClass.BARRIER),
                                     role="roadside", num_frames=T))
    return agents


def _pedestrians(road: RoadMap, rng: np.random.Generator, ego_xy: np.ndarray, agents: list[Agent],
                 num_frames: int) -> None:
    ped = AgentClass.PEDESTRIAN
    walks = [ln for ln in road.agent_lanes if ln.kind == "sidewalk"]
    for _ in range(int(rng.integers(0, 4))):
        walk = walks[int(rng.integers(len(walks)))]
        s_ego = _lane_s(walk.path, ego_xy)
        speed = rng.uniform(0.8, 1.6) * (1 if rng.random() < 0.5 else -1)
        agents.append(along_path(walk.path, s_ego + rng.uniform(-20.0, 60.0), speed, cls=ped,
                                 size_m=_size(rng, ped), role="sidewalk", num_frames=num_frames))
    if road.road_type in ("straight", "curve") and rng.random() < 0.25:
        # a pedestrian crossing the road ahead, from the right sidewalk to the left one
        s_c = road.ego_s_m + rng.uniform(25.0, 55.0)
        xy, h = road.route.interp(np.array([s_c]))
        right = np.array([np.sin(h[0]), -np.cos(h[0])])
        r_walk, l_walk = walks[0].path, walks[-1].path
        start = r_walk.interp(np.array([_lane_s(r_walk, xy[0])]))[0][0]
        end = l_walk.interp(np.array([_lane_s(l_walk, xy[0])]))[0][0]
        cross = Path.from_xy(np.stack([start - 3.0 * right, end]))
        speed = rng.uniform(1.1, 1.6)
        agents.append(along_path(cross, rng.uniform(0.0, 6.0), speed, cls=ped, size_m=_size(rng, ped),
                                 role="crossing_pedestrian", num_frames=num_frames))


# --------------------------------------------------------------------------------------------------
def _intersection_agents(road: RoadMap, rng: np.random.Generator, ego_v: float,
                         red_by_group: np.ndarray, num_frames: int) -> list[Agent]:
    agents: list[Agent] = []
    ego_xy = road.route.interp(np.array([road.ego_s_m]))[0][0]
    limit = float(road.speed_limit_mps.max())
    veh = AgentClass.VEHICLE
    movements = [ln for ln in road.agent_lanes if ln.stop_s_m is not None]

    def drive(lane: AgentLane, s0: float, v0: float, role: str) -> Agent:
        size = _size(rng, veh)
        red = red_by_group[_group(road, lane)]
        params = IDMParams(front_m=size[0] / 2, speed_factor=rng.uniform(0.8, 1.0))
        speed = curve_speed_limit(lane.path.curvature(), limit)
        plan = plan_idm(lane.path, s0_m=s0, v0_mps=min(v0, float(np.interp(s0, lane.path.s, speed))),
                        speed_limit_mps=speed, params=params, stop_line_m=lane.stop_s_m, red=red,
                        num_frames=num_frames)
        return _agent_from_s(lane.path, plan.s_m, plan.v_mps, cls=veh, size_m=size, role=role)

    # a lead vehicle on the ego's own movement
    if rng.random() < 0.5:
        s0 = road.ego_s_m + EGO_FRONT_M + rng.uniform(8.0, 30.0) + 2.5
        agents.append(drive(road.agent_lanes[road.ego_lane_index], s0, ego_v * rng.uniform(0.6, 1.0), "lead"))
    # crossing (north-south) and oncoming (from the east) traffic, and traffic leaving westwards
    for lane in movements:
        src = lane.kind.split("_")[0]
        if src == "W" or rng.random() > 0.35 or _crosses_ego(road, lane):
            continue
        red0 = bool(red_by_group[_group(road, lane)][0])
        v0 = limit * rng.uniform(0.5, 1.0)
        # facing red: far enough back to stop comfortably (no red-light runners)
        ahead = rng.uniform(-60.0, -6.0 - v0**2 / 4.0) if red0 else rng.uniform(-60.0, 10.0)
        role = "crossing" if src in ("N", "S") else "oncoming"
        agents.append(drive(lane, lane.stop_s_m + ahead, v0, role))
    for lane in movements:
        if lane.kind == "E_straight" and rng.random() < 0.4:
            s_ego = _lane_s(lane.path, ego_xy)
            size = _size(rng, veh)
            agents.append(along_path(lane.path, s_ego + rng.uniform(-20.0, 30.0),
                                     limit * rng.uniform(0.7, 1.0),
                                     cls=veh, size_m=size, role="oncoming_leaving", num_frames=num_frames))
    _pedestrians(road, rng, ego_xy, agents, num_frames)
    return agents


def _crosses_ego(road: RoadMap, lane: AgentLane) -> bool:
    """Oncoming movements that cut across the ego's movement during the same green phase (the ego would
    have to yield inside the intersection): left turns against a straight or right-turning ego, straight
    and right-turning traffic against a left-turning ego."""
    if not lane.kind.startswith("E_"):
        return False
    move = lane.kind.split("_", 1)[1]
    return (move == "left") != (road.info["turn"] == "left")


def _group(road: RoadMap, lane: AgentLane) -> int:
    return road.lights[lane.light][1] if lane.light is not None else 0


def spawn_agents(road: RoadMap, rng: np.random.Generator, *, ego_v_mps: float,
                 red_by_group: np.ndarray | None, num_frames: int = NUM_FRAMES) -> list[Agent]:
    """All agents of a scene over ``num_frames`` frames of 0.1 s (``red_by_group [2, num_frames]`` for
    intersections).

    The random draws do not depend on ``num_frames``: the same ``rng`` state gives the same agents, their
    first 51 frames equal to a logged scene's (intersection vehicles, which look 2 s ahead at their light,
    may differ in the last 2 s when the light changes after 5 s)."""
    if road.road_type == "intersection":
        if red_by_group is None or red_by_group.shape[-1] < num_frames:
            got = None if red_by_group is None else tuple(red_by_group.shape)
            raise ValueError(f"an intersection needs its light states red_by_group [2, {num_frames}], "
                             f"got {got}")
        agents = _intersection_agents(road, rng, ego_v_mps, red_by_group[:, :num_frames], num_frames)
    else:
        agents = _corridor_agents(road, rng, ego_v_mps, num_frames)
    for i, agent in enumerate(agents):
        agent.spawn_index = i
    return agents

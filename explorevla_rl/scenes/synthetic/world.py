"""One self-consistent synthetic scene: road, lights, agents, expert, reference, ego history, camera.

`generate_scene` is deterministic in its seed (one `numpy.random.Generator`, no clock, no set order).

Example:
    >>> from explorevla_rl.scenes.synthetic.world import generate_scene
    >>> scene = generate_scene(seed=3, road_type="curve", image_hw=(16, 28))
    >>> scene.validate()
    >>> scene.scene_type, tuple(scene.camera_image.shape), tuple(scene.expert_poses.shape)
    ('curve', (2, 3, 16, 28), (8, 3))
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch

from explorevla_rl import defaults, schema
from explorevla_rl.angles import wrap_angle
from explorevla_rl.scenes.scene import FORMAT_VERSION, Scene
from explorevla_rl.scenes.synthetic.agents import Agent, spawn_agents
from explorevla_rl.scenes.synthetic.geometry import (
    EGO_FRONT_M,
    EGO_REAR_M,
    Path,
    apply_se2,
    box_corners,
    boxes_overlap,
    ego_corners,
    poses_to_local,
)
from explorevla_rl.scenes.synthetic.planner import (
    DT_S,
    NUM_FRAMES,
    IDMParams,
    Obstacles,
    Plan,
    anticipated_speed,
    corridor_obstacles,
    plan_idm,
    plan_poses,
)
from explorevla_rl.scenes.synthetic.render import check_past_frames, render_scene_frames
from explorevla_rl.scenes.synthetic.roads import ROAD_TYPES, RoadMap, build_road
from explorevla_rl.schema import EGO_WHEEL_BASE_M, EGO_WIDTH_M

#: time of t0 in every synthetic log's clock before the per-scene offset (us)
BASE_TIME_US = 1_700_000_000_000_000
#: half width of the corridor the expert brakes for obstacles in (ego half width + 0.45 m)
CORRIDOR_HALF_WIDTH_M = EGO_WIDTH_M / 2 + 0.45
_MAX_ATTEMPTS = 6


def scene_token(seed: int) -> str:
    """16 hex characters derived from the seed (NAVSIM tokens are 16 hex characters)."""
    return hashlib.sha1(f"explorevla-synthetic:{seed}".encode()).hexdigest()[:16]


def _light_pattern(rng: np.random.Generator) -> tuple[str, np.ndarray]:
    """Red states ``[2, 51]`` of the ego's (0) and the crossing (1) phase group."""
    kind = str(rng.choice(["green", "red", "red_to_green", "green_to_red"], p=[0.35, 0.25, 0.2, 0.2]))
    k = np.arange(NUM_FRAMES)
    switch = int(rng.integers(10, 41))
    if kind == "green":
        g0 = np.zeros(NUM_FRAMES, dtype=bool)
        g1 = ~g0
    elif kind == "red":
        g0 = np.ones(NUM_FRAMES, dtype=bool)
        g1 = ~g0
    elif kind == "red_to_green":
        g0, g1 = k < switch, k >= switch - 10  # 1 s all-red before the ego's green
    else:
        g0, g1 = k >= switch, k < switch + 10
    return kind, np.stack([g0, g1])


def _agent_corners(agents: list[Agent]) -> np.ndarray:
    if not agents:
        return np.zeros((0, NUM_FRAMES, 4, 2))
    pose = np.stack([a.pose for a in agents])  # [A, T, 3]
    size = np.stack([a.size_m for a in agents])  # [A, 3]
    return box_corners(pose[..., :2], pose[..., 2], size[:, None, 0], size[:, None, 1])


def _present(agents: list[Agent]) -> np.ndarray:
    return np.stack([a.present for a in agents]) if agents else np.zeros((0, NUM_FRAMES), dtype=bool)


def _conflicts(poses: np.ndarray, v_mps: np.ndarray, corners: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Agents that touch the ego footprint (+0.3 m) or its constant-velocity projection at +0.3/0.6/0.9 s
    (the PDM TTC check) at any frame.

    Shapes:
        poses [T, 3], v_mps [T], corners [A, T, 4, 2], present [A, T] -> bool [A]
    """
    if corners.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    ego = ego_corners(poses, margin_m=0.3)  # [T, 4, 2]
    bad = (boxes_overlap(ego[None], corners) & present).any(-1)
    head = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=-1)
    ego_t = ego_corners(poses, margin_m=0.15)
    for k in (3, 6, 9):
        n = NUM_FRAMES - k
        shifted = ego_t[:n] + (v_mps[:n] * k * DT_S)[:, None, None] * head[:n, None, :]
        hit = boxes_overlap(shifted[None], corners[:, k:]) & present[:, k:] & present[:, :n]
        bad |= hit[:, :41].any(-1)
    return bad


def _drop_agent_overlaps(agents: list[Agent]) -> list[Agent]:
    """Keep agents in order, dropping any that touches an already kept one at a frame both are present."""
    kept: list[Agent] = []
    corners = _agent_corners(agents)
    kept_idx: list[int] = []
    for i, a in enumerate(agents):
        if kept_idx:
            other = corners[kept_idx]
            both = _present(agents)[kept_idx] & a.present[None]
            if (boxes_overlap(corners[i][None], other) & both).any():
                continue
        kept.append(a)
        kept_idx.append(i)
    return kept


def _obstacles(road: RoadMap, agents: list[Agent]) -> Obstacles:
    velocity = np.stack([a.velocity_mps for a in agents]) if agents else np.zeros((0, NUM_FRAMES, 2))
    return corridor_obstacles(road.route, _agent_corners(agents), velocity, _present(agents),
                              half_width_m=CORRIDOR_HALF_WIDTH_M)


def _plan(road: RoadMap, obstacles: Obstacles, params: IDMParams, *, v0: float, a0: float | None,
          red0: np.ndarray | None) -> Plan:
    stop = road.ego_stop[0] if road.ego_stop is not None else None
    return plan_idm(road.route, s0_m=road.ego_s_m, v0_mps=v0, a0_mps2=a0,
                    speed_limit_mps=road.speed_limit_mps, params=params, obstacles=obstacles,
                    stop_line_m=stop, red=red0)


def on_red_connector(road: RoadMap, plan: Plan, red: np.ndarray | None) -> np.ndarray:
    """Frames ``[51]`` at which the ego footprint is on its (red) lane connector: front past the stop line,
    rear not yet past the connector's end (the v2 traffic-light check)."""
    if red is None or road.ego_stop is None:
        return np.zeros(NUM_FRAMES, dtype=bool)
    front = plan.s_m + EGO_FRONT_M
    rear = plan.s_m - EGO_REAR_M
    return red & (front > road.ego_stop[0]) & (rear < road.info["conn_end_s"] + 0.5)


def _on_red(road: RoadMap, plan: Plan, red: np.ndarray | None) -> bool:
    return bool(on_red_connector(road, plan, red).any())


def _initial_speed(road: RoadMap, rng: np.random.Generator, red_by_group: np.ndarray | None) -> float:
    v_lim = anticipated_speed(road.route, road.speed_limit_mps, decel_mps2=1.2)
    v = float(np.interp(road.ego_s_m, road.route.s, v_lim)) * rng.uniform(0.6, 1.0)
    if road.ego_stop is not None and red_by_group is not None and red_by_group[road.ego_stop[1]][:25].any():
        gap = road.ego_stop[0] - road.ego_s_m - EGO_FRONT_M - 3.0
        v = min(v, float(np.sqrt(2 * 1.3 * max(gap, 0.0))))
    return max(v, 0.0)


def build_world(*, seed: int, road_type: str) -> dict:
    """Road, lights, agents and the expert / reference plans of one scene, in the road frame.

    Also returns ``agent_seed`` (the agents' generator seed) and ``rng`` (positioned where
    `generate_scene` draws the global placement), from which the closed-loop world rebuilds the scene."""
    if road_type not in ROAD_TYPES:
        raise ValueError(f"unknown road_type {road_type!r}; choose one of {ROAD_TYPES}")
    rng = np.random.default_rng(seed)
    road = build_road(road_type, rng)
    light_kind, red_by_group = _light_pattern(rng) if road.lights else ("none", None)
    expert_params = IDMParams(speed_factor=rng.uniform(0.88, 1.0), a_max_mps2=rng.uniform(1.2, 1.8))
    reference_params = IDMParams()
    v0 = _initial_speed(road, rng, red_by_group)
    agent_seed = int(rng.integers(1 << 62))
    for _ in range(2):  # a light the ego cannot stop for is turned into a plain green
        agents = _drop_agent_overlaps(spawn_agents(road, np.random.default_rng(agent_seed), ego_v_mps=v0,
                                                   red_by_group=red_by_group))
        red0 = red_by_group[road.ego_stop[1]] if red_by_group is not None else None
        for _attempt in range(_MAX_ATTEMPTS):
            obstacles = _obstacles(road, agents)
            first = _plan(road, obstacles, expert_params, v0=v0, a0=None, red0=red0)
            a0 = float(np.clip(first.a_mps2[0], -3.0, min(1.5, v0 / 1.5)))
            expert = _plan(road, obstacles, expert_params, v0=v0, a0=a0, red0=red0)
            reference = _plan(road, obstacles, reference_params, v0=v0, a0=a0, red0=red0)
            corners, present = _agent_corners(agents), _present(agents)
            bad = np.zeros(len(agents), dtype=bool)
            for plan in (expert, reference):
                bad |= _conflicts(plan_poses(road.route, plan), plan.v_mps, corners, present)
            if not bad.any():
                break
            agents = [a for a, b in zip(agents, bad) if not b]
        else:
            corners, present = _agent_corners(agents), _present(agents)
            bad = np.zeros(len(agents), dtype=bool)
            for plan in (expert, reference):
                bad |= _conflicts(plan_poses(road.route, plan), plan.v_mps, corners, present)
            agents = [a for a, b in zip(agents, bad) if not b]
        if red_by_group is None or not (_on_red(road, expert, red0) or _on_red(road, reference, red0)):
            break
        light_kind = "green"
        red_by_group = np.stack([np.zeros(NUM_FRAMES, dtype=bool), np.ones(NUM_FRAMES, dtype=bool)])
    return {"road": road, "agents": agents, "expert": expert, "reference": reference, "a0": a0, "v0": v0,
            "red_by_group": red_by_group, "light_kind": light_kind, "rng": rng, "agent_seed": agent_seed,
            "expert_params": expert_params}


def global_placement(rng: np.random.Generator) -> np.ndarray:
    """The random SE(2) transform ``(x, y, theta)`` from the road frame to global coordinates."""
    return np.array([rng.uniform(-5000.0, 5000.0), rng.uniform(-5000.0, 5000.0), rng.uniform(-np.pi, np.pi)])


def ego_history(road: RoadMap, v0: float, a0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ego states at t0 - 1.5, -1.0, -0.5, 0 s: constant acceleration ``a0`` back in time along the route.

    Returns poses [4, 3] (road frame), velocity [4, 2], acceleration [4, 2] (body), steering [4]."""
    t = -schema.EGO_HISTORY_INTERVAL_S * np.arange(schema.NUM_EGO_HISTORY - 1, -1, -1)
    s = road.ego_s_m + v0 * t + 0.5 * a0 * t**2
    v = np.maximum(v0 + a0 * t, 0.0)
    xy, h = road.route.interp(s)
    kappa = np.interp(s, road.route.s, road.route.curvature())
    poses = np.concatenate([xy, h[:, None]], axis=-1)
    vel = np.stack([v, np.zeros_like(v)], axis=-1)
    acc = np.stack([np.full_like(v, a0), v**2 * kappa], axis=-1)
    return poses, vel, acc, np.arctan(EGO_WHEEL_BASE_M * kappa)


def generate_scene(*, seed: int, road_type: str, image_hw: tuple[int, int] = (64, 112), split: str = "train",
                   log_name: str | None = None, timestamp_us: int | None = None,
                   token: str | None = None, past_frames: int = defaults.NUM_PAST_FRAMES) -> Scene:
    """One synthetic scene of ``road_type`` (one of `ROAD_TYPES`) from ``seed``, with ``past_frames`` camera
    frames before the current one (0.5 s apart, up to 3; the rest of the scene does not depend on it).

    ``log_name``, ``timestamp_us`` and ``token`` default to values derived from the seed."""
    if len(image_hw) != 2 or min(int(image_hw[0]), int(image_hw[1])) < 1:
        raise ValueError(f"image_hw must be (height, width) with both >= 1, got {tuple(image_hw)}")
    image_hw = (int(image_hw[0]), int(image_hw[1]))
    check_past_frames(past_frames)
    w = build_world(seed=seed, road_type=road_type)
    scene, _ = scene_from_world(w, seed=seed, image_hw=image_hw, split=split, log_name=log_name,
                                timestamp_us=timestamp_us, token=token)
    render_scene_frames(scene, image_hw=image_hw, past_frames=past_frames)
    return scene


def scene_from_world(w: dict, *, seed: int, image_hw: tuple[int, int], split: str = "train",
                     log_name: str | None = None, timestamp_us: int | None = None,
                     token: str | None = None) -> tuple[Scene, np.ndarray]:
    """The `Scene` of a `build_world` result (camera frames left black) and its global placement
    ``(x, y, theta)`` (drawn from ``w["rng"]``, which this advances)."""
    road_type = w["road"].road_type
    road, agents, expert, reference = w["road"], w["agents"], w["expert"], w["reference"]
    rng: np.random.Generator = w["rng"]
    # a random global SE(2) placement of the road frame
    g = global_placement(rng)
    hist_pose, hist_vel, hist_acc, hist_steer = ego_history(road, w["v0"], w["a0"])
    hist_global = np.concatenate([apply_se2(g, hist_pose[:, :2]), wrap_angle(hist_pose[:, 2:] + g[2])], -1)
    origin_road = hist_pose[-1]
    exp_poses = plan_poses(road.route, expert)
    ref_poses = plan_poses(road.route, reference)
    expert_rel = poses_to_local(origin_road, exp_poses[5::5][: schema.NUM_POSES])
    reference_rel = poses_to_local(origin_road, ref_poses[1:])
    t0 = int(timestamp_us) if timestamp_us is not None else BASE_TIME_US
    f64 = torch.float64
    # map
    polys = road.polygons
    n_vert = max(len(p.ring) for p in polys)
    poly_xy = np.zeros((len(polys), n_vert, 2))
    for i, p in enumerate(polys):
        poly_xy[i, : len(p.ring)] = apply_se2(g, p.ring)
    # the route centerline from 40 m behind to 160 m ahead of the ego (beyond any 5 s of driving), 1 m apart
    s_c = np.arange(max(road.ego_s_m - 40.0, 0.0), min(road.ego_s_m + 160.0, road.route.length_m), 1.0)
    xy_c, h_c = road.route.interp(s_c)
    centre = Path(xy=xy_c, s=s_c - s_c[0], heading=h_c)
    centerline = np.concatenate([apply_se2(g, centre.xy), wrap_angle(centre.heading + g[2])[:, None]], -1)
    # agents
    A = len(agents)
    a_pose = np.zeros((A, NUM_FRAMES, 3))
    a_vel = np.zeros((A, NUM_FRAMES, 2))
    c, s_ = np.cos(g[2]), np.sin(g[2])
    for i, a in enumerate(agents):
        a_pose[i, :, :2] = apply_se2(g, a.pose[:, :2])
        a_pose[i, :, 2] = wrap_angle(a.pose[:, 2] + g[2])
        a_vel[i] = np.stack([c * a.velocity_mps[:, 0] - s_ * a.velocity_mps[:, 1],
                             s_ * a.velocity_mps[:, 0] + c * a.velocity_mps[:, 1]], axis=-1)
    token = token if token is not None else scene_token(seed)
    lights = road.lights
    red = w["red_by_group"]
    command = schema.Command(road.command)
    light_red = np.stack([red[grp] for _, grp in lights]) if lights else np.zeros((0, NUM_FRAMES), dtype=bool)
    scene = Scene(
        token=token, log_name=log_name if log_name is not None else f"synthetic-{seed}", source="synthetic",
        data_split=split, scene_type=road_type, command_text=schema.COMMAND_TEXT[command],
        timestamp_us=torch.tensor(t0, dtype=torch.int64),
        format_version=torch.tensor(FORMAT_VERSION, dtype=torch.int64),
        ego_time_us=torch.tensor([t0 - 1_500_000, t0 - 1_000_000, t0 - 500_000, t0], dtype=torch.int64),
        ego_pose=torch.tensor(hist_global, dtype=f64),
        ego_velocity_mps=torch.tensor(hist_vel, dtype=f64),
        ego_acceleration_mps2=torch.tensor(hist_acc, dtype=f64),
        ego_steering_rad=torch.tensor(hist_steer, dtype=f64),
        command=torch.tensor(int(command), dtype=torch.int64),
        camera_image=torch.zeros(2, 3, *image_hw, dtype=torch.uint8),
        camera_depth_m=torch.zeros(2, *image_hw, dtype=torch.float32),
        future_image=torch.zeros(1, 3, *image_hw, dtype=torch.uint8),
        future_depth_m=torch.zeros(1, *image_hw, dtype=torch.float32),
        camera_intrinsics=torch.eye(3), camera_extrinsics=torch.eye(4),
        expert_poses=torch.tensor(expert_rel, dtype=f64), has_expert=torch.tensor(True),
        agent_class=torch.tensor([int(a.cls) for a in agents], dtype=torch.int64),
        agent_size_m=torch.tensor(np.stack([a.size_m for a in agents]) if A else np.zeros((0, 3)), dtype=f64),
        agent_present=torch.tensor(_present(agents)),
        agent_pose=torch.tensor(a_pose, dtype=f64), agent_velocity_mps=torch.tensor(a_vel, dtype=f64),
        agent_valid=torch.ones(A, dtype=torch.bool),
        agent_tokens=[f"{token}_{a.role}_{i:02d}" for i, a in enumerate(agents)],
        polygon_xy=torch.tensor(poly_xy, dtype=f64),
        polygon_num_vertices=torch.tensor([len(p.ring) for p in polys], dtype=torch.int64),
        polygon_layer=torch.tensor([int(p.layer) for p in polys], dtype=torch.int64),
        polygon_on_route=torch.tensor([p.on_route for p in polys], dtype=torch.bool),
        polygon_tokens=[p.token for p in polys],
        centerline=torch.tensor(centerline, dtype=f64),
        centerline_valid=torch.ones(len(centerline), dtype=torch.bool),
        light_polygon_index=torch.tensor([i for i, _ in lights], dtype=torch.int64),
        light_red=torch.tensor(light_red, dtype=torch.bool),
        light_valid=torch.ones(len(lights), dtype=torch.bool),
        reference_poses=torch.tensor(reference_rel, dtype=f64),
        reference_interval_s=torch.tensor(DT_S, dtype=f64),
        reference_valid=torch.ones(len(reference_rel), dtype=torch.bool),
        batch_size=[],
    )
    return scene, g

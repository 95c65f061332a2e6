"""The privileged expert: the world's own planner, replanning from the ego's state at every step.

At each step it plans as the scene's expert does (`scenes.synthetic.planner.plan_idm`: IDM along the
route with the scenario's expert parameters, braking for boxes in its corridor now or within 2 s and for
red lights), starting from the ego's projection on the route with its current speed and acceleration,
over the next 5 s of the agents' log. Against reactive agents the log is shifted by each agent's current
offset from it (they may have fallen behind). The plan's poses at 0.5 s, 1.0 s, ... are the action, in
the ego's rear-axle frame: the tracker pulls the ego back onto the route when it has drifted. Knowing the
tracker, the expert corrects its poses for the tracker's lag on tight turns (`compensate_tracking`).

Example:
    >>> import torch
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> from explorevla_rl.sim.world import ClosedLoopWorld
    >>> from explorevla_rl.sim.expert import expert_actions
    >>> world = ClosedLoopWorld([build_scenario(seed=2, road_type="merge", duration_s=1.0)], image_hw=None)
    >>> action = expert_actions(world)
    >>> action.shape, bool(action[0, -1, 0] > action[0, 0, 0])
    (torch.Size([1, 8, 3]), True)
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from explorevla_rl import schema
from explorevla_rl.angles import wrap_angle
from explorevla_rl.scenes.synthetic.geometry import box_corners, poses_to_local, to_local
from explorevla_rl.scenes.synthetic.planner import NUM_FRAMES, corridor_obstacles, plan_idm, plan_poses
from explorevla_rl.scenes.synthetic.world import CORRIDOR_HALF_WIDTH_M
from explorevla_rl.scoring.simulation import StateIndex
from explorevla_rl.sim.scenario import Scenario

__all__ = ["expert_actions"]

_STEP = round(schema.POSE_INTERVAL_S / schema.CONTEXT_INTERVAL_S)  # 10 Hz frames between poses
TRACKING_ITERATIONS = 2


def _road_frame(sc: Scenario) -> dict[str, np.ndarray]:
    """The scenario's log in its road frame (cached on the scenario)."""
    cached = sc.info.get("_road_log")
    if cached is None:
        g = sc.placement
        c, s = np.cos(g[2]), np.sin(g[2])
        vel = sc.agent_velocity_mps
        cached = {
            "xy": to_local(g, sc.agent_pose[..., :2]),
            "heading": sc.agent_pose[..., 2] - g[2],
            "velocity": np.stack([c * vel[..., 0] + s * vel[..., 1], -s * vel[..., 0] + c * vel[..., 1]], -1),
        }
        sc.info["_road_log"] = cached
    return cached


def _ego_red(sc: Scenario) -> np.ndarray | None:
    if sc.ego_stop is None:
        return None
    hit = sc.light_group == sc.ego_stop[1]
    return sc.light_red[hit][0] if hit.any() else None


def plan_row(
    sc: Scenario, state: np.ndarray, frame: int, agent_pose_now: np.ndarray | None = None
) -> np.ndarray:
    """The expert's trajectory ``[8, 3]`` (rear-axle frame) from ego ``state [11]`` (global) at ``frame``.

    ``agent_pose_now [A, 3]`` (global box centres at ``frame``) shifts the log's future by each agent's
    current offset from it (reactive agents); ``None`` uses the log as it is.
    """
    g, road = sc.placement, sc.road
    log = _road_frame(sc)
    T = sc.num_frames
    window = np.clip(np.arange(frame, frame + NUM_FRAMES), 0, T - 1)
    xy = log["xy"][:, window]  # [A, 51, 2]
    if agent_pose_now is not None and len(xy):
        now = to_local(g, agent_pose_now[:, :2])
        xy = xy + (now - log["xy"][:, frame])[:, None, :]
    heading = log["heading"][:, window]
    size = sc.agent_size_m
    corners = (
        box_corners(xy, heading, size[:, None, 0], size[:, None, 1])
        if len(xy)
        else np.zeros((0, NUM_FRAMES, 4, 2))
    )
    obstacles = corridor_obstacles(
        road.route,
        corners,
        log["velocity"][:, window],
        sc.agent_present[:, window],
        half_width_m=CORRIDOR_HALF_WIDTH_M,
    )
    ego_xy = to_local(g, state[None, :2])
    ego_pose = np.array([ego_xy[0, 0], ego_xy[0, 1], state[StateIndex.HEADING] - g[2]])
    s0, _ = road.route.project(ego_xy)
    red = _ego_red(sc)
    plan = plan_idm(
        road.route,
        s0_m=float(s0[0]),
        v0_mps=max(float(state[StateIndex.VELOCITY_X]), 0.0),
        a0_mps2=float(state[StateIndex.ACCELERATION_X]),
        speed_limit_mps=road.speed_limit_mps,
        params=sc.expert_params,
        obstacles=obstacles,
        stop_line_m=sc.ego_stop[0] if sc.ego_stop is not None else None,
        red=red[window] if red is not None else None,
    )
    poses = plan_poses(road.route, plan)[_STEP::_STEP][: schema.NUM_POSES]
    return poses_to_local(ego_pose, poses)


def _to_rear_axle_frame(poses: Tensor, origin: Tensor) -> Tensor:
    """Global poses ``[n, P, 3]`` in the frame of ``origin [n, 3]``."""
    c, s = torch.cos(origin[:, None, 2]), torch.sin(origin[:, None, 2])
    dx, dy = poses[..., 0] - origin[:, None, 0], poses[..., 1] - origin[:, None, 1]
    dh = poses[..., 2] - origin[:, None, 2]
    return torch.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(dh)], -1)


def compensate_tracking(
    world, idx: Tensor, target: Tensor, *, iterations: int = TRACKING_ITERATIONS
) -> Tensor:
    """Poses ``[n, 8, 3]`` whose tracked simulation passes through ``target``'s positions.

    The tracker lags on tight turns (the ego runs wide by up to half a metre on the smallest connectors):
    each iteration simulates the current poses with the world's tracker and moves them by the error of
    the tracked poses at 0.5 s, 1.0 s, ... (position and heading: the tracker weighs heading errors ten
    times more than lateral ones, so moving positions alone does not steer it)."""
    poses = target.clone()
    cur = world.ego[idx, world.frame[idx]]
    step = round(schema.POSE_INTERVAL_S / schema.CONTEXT_INTERVAL_S)
    for _ in range(iterations):
        states = world.track(idx, poses)  # [n, 41, 11]
        tracked = _to_rear_axle_frame(states[:, step::step, :3], cur[:, :3])  # [n, 8, 3]
        error = target - tracked
        error[..., 2] = wrap_angle(error[..., 2])
        poses = poses + error
    return poses


def expert_actions(
    world, rows: Tensor | None = None, *, tracking_iterations: int = TRACKING_ITERATIONS
) -> Tensor:
    """The expert's trajectories for a `sim.world.ClosedLoopWorld`'s rows (default: all; done rows get
    zeros), float32 ``[B, 8, 3]`` on the world's device, corrected for the tracker's lag
    (`compensate_tracking`; ``tracking_iterations=0``: the planner's poses as they are)."""
    B = world.num_rows
    out = torch.zeros(B, schema.NUM_POSES, 3, dtype=torch.float64)
    wanted = ~world.done if rows is None else torch.as_tensor(rows, device=world.device).bool() & ~world.done
    state = world.current_state().cpu().numpy()
    frame = world.frame.cpu().tolist()
    scn = world.row_scenario.cpu().tolist()
    chosen = wanted.nonzero().flatten().cpu()
    for r in chosen.tolist():
        sc = world.scenarios[scn[r]]
        now = world.agent_pose[r, : sc.num_agents, frame[r]].cpu().numpy() if world.reactive else None
        out[r] = torch.from_numpy(plan_row(sc, state[r], frame[r], now))
    out = out.to(world.device)
    if tracking_iterations and chosen.numel():
        idx = chosen.to(world.device)
        out[idx] = compensate_tracking(world, idx, out[idx], iterations=tracking_iterations)
    return out.to(torch.float32)

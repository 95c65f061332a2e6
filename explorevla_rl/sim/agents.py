"""The world's agents: the log replayed (non-reactive), or IDM drivers that follow it (reactive).

Non-reactive agents are the scenario's log frame by frame (`ScenarioBatch.agent_pose`), blind to the
ego. Reactive agents are the same drivers: each vehicle and cyclist ("mover") follows its planned speed
profile along its path while nothing is in its way, and brakes by the intelligent driver model (IDM,
`sim.functional.idm_acceleration`) for the nearest box in its corridor ahead:

* the ego where it is now and, while it is not in the agent's lane yet, where it will be within 2 s at
  its current speed and heading (an agent yields to an ego entering its lane at a merge, or crossing its
  path at an intersection);
* other agents (so that a queue forms behind a driver who yields) and static objects;
* a red light at its stop line, once it has fallen behind its plan (on plan it already stops there).

A lead counts once it is nearer than IDM's desired gap plus one second of travel; the driver then takes
IDM's speed when that is below its plan's. Braking is bounded at 6 m/s^2. An agent that never had to
brake is exactly on its plan (same numbers); one that did drifts back to its planned speed with a 2 s time
constant and stays behind its planned position. Pedestrians and static objects replay their log.

The non-reactive log is this same model driven by the world's expert instead of the policy
(`sim.log.react_to_expert`).

Example:
    >>> import torch
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> from explorevla_rl.sim.batch import collate_scenarios
    >>> from explorevla_rl.sim.agents import initial_state, mover_boxes
    >>> batch = collate_scenarios([build_scenario(seed=4, road_type="straight", duration_s=2.0)])
    >>> state = initial_state(batch, torch.tensor([0]))
    >>> pose, _, present = mover_boxes(batch, torch.tensor([0]), torch.tensor([0]), state)
    >>> bool(torch.equal(pose[present], batch.mover_plan_pose[:, :, 0][present]))  # frame 0: on the plan
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from explorevla_rl.angles import wrap_angle
from explorevla_rl.scoring import geometry
from explorevla_rl.sim import functional as F
from explorevla_rl.sim.batch import ScenarioBatch
from explorevla_rl.sim.scenario import DT_S

__all__ = ["AgentState", "agents_at", "initial_state", "mover_boxes", "step_reactive", "take"]

LOOKAHEAD_M = torch.arange(0.0, 75.01, 2.5)  # corridor samples ahead of the front bumper
EGO_PREDICTION_S = (0.5, 1.0, 1.5, 2.0)  # the ego's future boxes an agent yields to
INTERACTION_MARGIN_S = 1.0  # a lead counts within IDM's desired gap plus this much travel
MAX_BRAKE_MPS2 = 6.0
RECOVERY_TIME_S = 2.0  # an agent that braked returns to its planned speed with this time constant
COMMIT_DECEL_MPS2 = 3.0  # a red light needing harder braking than this is driven through
MIN_STOP_GAP_M = 2.5


@dataclass
class AgentState:
    """Reactive movers' state along their paths.

    Shapes:
        s_m, v_mps [B, M] (arc length of the box centre, speed); on_plan bool [B, M] (still exactly on its
        log); speed_deficit_mps [B, M] (planned speed minus speed)

    Example:
        >>> z = torch.zeros(1, 2)
        >>> AgentState(z, z, z.bool(), z).clone().s_m.shape
        torch.Size([1, 2])
    """

    s_m: Tensor
    v_mps: Tensor
    on_plan: Tensor
    speed_deficit_mps: Tensor

    def clone(self) -> AgentState:
        return AgentState(*(getattr(self, f.name).clone() for f in fields(self)))

    def assign(self, rows: Tensor, other: AgentState) -> None:
        """Overwrite ``rows`` with ``other``'s rows (``other`` has ``len(rows)`` rows)."""
        for f in fields(self):
            getattr(self, f.name)[rows] = getattr(other, f.name)


def initial_state(batch: ScenarioBatch, scenario: Tensor) -> AgentState:
    """Every mover on its plan at frame 0. Shapes: scenario int64 [B] -> fields [B, M]."""
    s = batch.mover_s_m[scenario, :, 0]
    v = batch.mover_speed_mps[scenario, :, 0]
    return AgentState(s.clone(), v.clone(), torch.ones_like(s, dtype=torch.bool), torch.zeros_like(s))


def take(x: Tensor, scenario: Tensor, frame: Tensor) -> Tensor:
    """``x[scenario[b], :, frame[b]]`` for ``x [S, K, T, ...]`` without copying whole rows -> [B, K, ...]."""
    k = torch.arange(x.shape[1], device=x.device)
    return x[scenario[:, None], k[None, :], frame[:, None]]


def _path_points(batch: ScenarioBatch, scenario: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
    """Points and headings of each row's movers' paths at arc lengths ``s [B, M, Q]``."""
    first, last, offset, length = (x[scenario] for x in batch.mover_path)
    p = batch.paths
    return F.path_interp(p.key, p.xy, p.heading, first, last, offset, length, s)


def mover_boxes(
    batch: ScenarioBatch, scenario: Tensor, frame: Tensor, state: AgentState
) -> tuple[Tensor, Tensor, Tensor]:
    """Box-centre poses, velocities and presence of the movers at ``frame`` from their state.

    Shapes:
        scenario, frame int64 [B] -> pose [B, M, 3], velocity_mps [B, M, 2], present bool [B, M]
    """
    xy, h = _path_points(batch, scenario, state.s_m[..., None])
    xy, h = xy[..., 0, :], h[..., 0]  # [B, M, 2], [B, M]
    lat = take(batch.mover_lateral_m, scenario, frame)
    lat_rate = take(batch.mover_lateral_rate_mps, scenario, frame)
    normal = torch.stack([-torch.sin(h), torch.cos(h)], -1)
    xy = xy + lat[..., None] * normal
    heading = h + torch.atan2(lat_rate, state.v_mps.abs().clamp(min=0.5))
    tangent = torch.stack([torch.cos(h), torch.sin(h)], -1)
    velocity = state.v_mps[..., None] * tangent + lat_rate[..., None] * normal
    valid = batch.mover_valid[scenario]
    present = (state.s_m >= 0.0) & (state.s_m <= batch.mover_path[3][scenario]) & valid
    pose = torch.cat([xy, wrap_angle(heading)[..., None]], -1)
    # on its plan: the plan's own numbers
    on = state.on_plan
    pose = torch.where(on[..., None], take(batch.mover_plan_pose, scenario, frame), pose)
    velocity = torch.where(on[..., None], take(batch.mover_plan_velocity_mps, scenario, frame), velocity)
    present = torch.where(on, take(batch.mover_plan_present, scenario, frame), present) & valid
    return pose, velocity, present


def agents_at(
    batch: ScenarioBatch, scenario: Tensor, frame: Tensor, state: AgentState | None
) -> tuple[Tensor, Tensor, Tensor]:
    """Every agent's box-centre pose, velocity and presence at ``frame``: the log, or with ``state`` the
    reactive movers' own boxes (the other agents are the same in the log and the plans).

    Shapes:
        scenario, frame int64 [B] -> pose [B, A, 3], velocity_mps [B, A, 2], present bool [B, A]
    """
    pose = take(batch.agent_pose, scenario, frame)
    velocity = take(batch.agent_velocity_mps, scenario, frame)
    present = take(batch.agent_present, scenario, frame) & batch.agent_valid[scenario]
    if state is None or batch.mover_agent.shape[1] == 0:
        return pose, velocity, present
    m_pose, m_vel, m_present = mover_boxes(batch, scenario, frame, state)
    idx = batch.mover_agent[scenario]  # [B, M]
    b, m = (idx >= 0).nonzero(as_tuple=True)
    a = idx[b, m]
    pose[b, a] = m_pose[b, m]
    velocity[b, a] = m_vel[b, m]
    present[b, a] = m_present[b, m]
    return pose, velocity, present


def _ego_boxes(ego_state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The ego box now and at `EGO_PREDICTION_S` at constant speed and heading: centres [B, 5, 2],
    headings [B, 5], speeds [B, 5] (the predicted ones count as standing)."""
    box = geometry.ego_obb(ego_state[:, :3])
    v = ego_state[:, 3]
    ahead = torch.tensor((0.0, *EGO_PREDICTION_S), dtype=ego_state.dtype, device=ego_state.device)
    shift = v[:, None] * ahead  # [B, 5]
    cx = box.cx[:, None] + box.cos[:, None] * shift
    cy = box.cy[:, None] + box.sin[:, None] * shift
    heading = ego_state[:, 2:3].expand(-1, len(ahead))
    speed = torch.cat([v[:, None], torch.zeros_like(shift[:, 1:])], 1)
    return torch.stack([cx, cy], -1), heading, speed


def step_reactive(
    batch: ScenarioBatch,
    scenario: Tensor,
    frame: Tensor,
    state: AgentState,
    agents: tuple[Tensor, Tensor, Tensor],
    ego_state: Tensor,
) -> AgentState:
    """Advance the reactive movers from ``frame`` to ``frame + 1`` (0.1 s).

    ``agents`` are every agent's boxes at ``frame`` (`agents_at`), ``ego_state`` the ego's simulated
    state at ``frame`` (`scoring.simulation.StateIndex` columns, global).

    Shapes:
        scenario, frame int64 [B]; agents ([B, A, 3], [B, A, 2], bool [B, A]); ego_state [B, 11]
    """
    B, M = state.s_m.shape
    if M == 0 or B == 0:
        return state.clone()
    dtype, device = state.s_m.dtype, state.s_m.device
    size = batch.agent_size_m[scenario]  # [B, A, 3]
    me = batch.mover_agent[scenario]  # [B, M]
    mover_size = torch.gather(size, 1, me.clamp(min=0)[..., None].expand(-1, -1, 3))  # [B, M, 3]
    half_len, half_wid = mover_size[..., 0] / 2, mover_size[..., 1] / 2
    lat = take(batch.mover_lateral_m, scenario, frame)
    # corridor samples ahead of each mover's front bumper, at its lateral offset
    ahead = LOOKAHEAD_M.to(device=device, dtype=dtype)
    s_query = state.s_m[..., None] + half_len[..., None] + ahead  # [B, M, S]
    xy, h = _path_points(batch, scenario, s_query)
    xy = xy + lat[..., None, None] * torch.stack([-torch.sin(h), torch.cos(h)], -1)
    along = ahead.expand(B, M, -1)
    # candidates: every agent (but itself), then the ego's five boxes
    pose, velocity, present = agents
    ego_c, ego_h, ego_v = _ego_boxes(ego_state)
    A = pose.shape[1]
    centers = torch.cat([pose[..., :2], ego_c], 1)  # [B, A + 5, 2]
    headings = torch.cat([pose[..., 2], ego_h], 1)
    hl = torch.cat([size[..., 0] / 2, torch.full_like(ego_h, geometry.EGO_HALF_LENGTH_M)], 1)
    hw = torch.cat([size[..., 1] / 2, torch.full_like(ego_h, geometry.EGO_HALF_WIDTH_M)], 1)
    speed = torch.cat([torch.linalg.vector_norm(velocity, dim=-1), ego_v], 1)
    cand = torch.cat([present, torch.ones_like(ego_v, dtype=torch.bool)], 1)  # [B, C]
    not_self = torch.arange(A + ego_v.shape[1], device=device)[None, None, :] != me[..., None]
    valid = cand[:, None, :] & not_self  # [B, M, C]
    gaps, speeds, in_lane = F.corridor_gaps(xy, h, along, half_wid, centers, headings, hl, hw, speed, valid)
    # the ego's future boxes count only while the ego is not in the lane already (ahead or behind): they
    # are for an ego about to enter it, not for one following or leading in it
    entering = ~in_lane[..., A : A + 1]  # [B, M, 1]
    gaps = torch.cat(
        [
            gaps[..., : A + 1],
            torch.where(entering, gaps[..., A + 1 :], torch.full_like(gaps[..., A + 1 :], math.inf)),
        ],
        -1,
    )
    gap, lead_v = F.nearest_lead(gaps, speeds)
    # red lights at the stop line, for movers behind their plan
    v = state.v_mps
    stop = batch.mover_stop_s_m[scenario]
    group = batch.mover_light_group[scenario]
    red = take(batch.group_red, scenario, frame)  # [B, 2]
    red_here = torch.gather(red, 1, group.clamp(min=0)) & (group >= 0)
    stop_gap = stop - state.s_m - half_len
    needed = v * v / (2.0 * (stop_gap - MIN_STOP_GAP_M).clamp(min=0.1))
    at_light = red_here & ~state.on_plan & (stop_gap > 0.0) & ~((needed >= COMMIT_DECEL_MPS2) & (v > 1.0))
    use_stop = at_light & (stop_gap < gap)
    gap = torch.where(use_stop, stop_gap, gap)
    lead_v = torch.where(use_stop, torch.zeros_like(lead_v), lead_v)
    # IDM against the lead where it is near enough; otherwise follow the plan
    plan_v = take(batch.mover_speed_mps, scenario, frame)
    plan_v1 = take(batch.mover_speed_mps, scenario, frame + 1)
    plan_s1 = take(batch.mover_s_m, scenario, frame + 1)
    closing = v - lead_v
    in_range = gap < F.desired_gap(v, closing) + v * INTERACTION_MARGIN_S
    accel = F.idm_acceleration(v, plan_v.clamp(min=0.5), gap_m=gap, closing_mps=closing).clamp(
        min=-MAX_BRAKE_MPS2
    )
    decay = 1.0 - DT_S / RECOVERY_TIME_S
    v_free = plan_v1 - state.speed_deficit_mps * decay
    v_idm = (v + accel * DT_S).clamp(min=0.0)
    brake = in_range & torch.isfinite(gap) & (v_idm < v_free)
    v_new = torch.where(brake, v_idm, v_free).clamp(min=0.0)
    on_plan = state.on_plan & ~brake
    s_new = torch.where(on_plan, plan_s1, state.s_m + 0.5 * (v + v_new) * DT_S)
    v_new = torch.where(on_plan, plan_v1, v_new)
    deficit = torch.where(on_plan, torch.zeros_like(v_new), plan_v1 - v_new)
    return AgentState(s_new, v_new, on_plan, deficit)

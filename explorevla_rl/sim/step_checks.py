"""The closed-loop world's per-step checks, built on the PDM scorer's metric functions.

Each replanning step executes a few 0.1 s states; `step_checks` scores them against the agents' boxes at
the same frames with the scorer's own code (`scoring.metrics`, `scoring.collisions`, `scoring.area_flags`):

* **NC** (`no_at_fault_collision`, nuPlan's at-fault rules: a stopped ego, a rear hit and a lateral hit
  while in one lane are not at fault; at fault scores 0 for agents, 0.5 for static objects). A track's
  first contact decides, once for the episode: tracks touched in an earlier step are left out.
* **DAC** (`drivable_area`): every corner on the drivable area at every executed state.
* **TTC** (`time_to_collision`): at each executed state the ego box is moved along its heading by
  0.3, 0.6 and 0.9 s of its speed and tested against the agents' boxes moved by their velocity as long
  (constant velocity: the future is unknown while driving), with the scorer's angle and area filters.
* the ego-area flags (oncoming traffic) and box centres that driving-direction compliance reads.

Example:
    >>> import torch
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> from explorevla_rl.sim.batch import collate_scenarios
    >>> from explorevla_rl.sim.step_checks import map_context
    >>> ctx = map_context(collate_scenarios([build_scenario(seed=2, road_type="curve", duration_s=2.0)]))
    >>> ctx.version, ctx.agent_obb.cx.shape
    ('v1', torch.Size([1, 0, 1]))
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from explorevla_rl import schema
from explorevla_rl.scoring import geometry
from explorevla_rl.scoring import metrics as M
from explorevla_rl.scoring.collisions import STOPPED_EGO_SPEED_MPS, TTC_OFFSETS
from explorevla_rl.scoring.geometry import OBB
from explorevla_rl.sim.batch import ScenarioBatch
from explorevla_rl.sim.scenario import DT_S

__all__ = ["agent_context", "map_context", "step_checks"]

_TTC_FRAMES = max(TTC_OFFSETS) + 1  # constant-velocity frames 0 .. 0.9 s


def map_context(batch: ScenarioBatch) -> M.MetricContext:
    """A `MetricContext` of the scenarios' maps (local frame: minus each scenario's ego start), no agents."""
    S = batch.origin.shape[0]
    f64, device = torch.float64, batch.origin.device
    empty = torch.zeros(S, 0, 1, dtype=f64, device=device)
    no_lights = torch.zeros(S, 0, 1, 2, dtype=f64, device=device)
    return M.MetricContext(
        version="v1",
        origin=batch.origin,
        agent_obb=OBB(empty, empty, empty, empty, empty, empty),
        agent_present=empty.bool(),
        agent_radius=empty[..., 0],
        agent_is_agent=empty[..., 0].bool(),
        agent_stopped=empty[..., 0].bool(),
        polygons=batch.polygons,
        polygon_layer=batch.polygon_layer,
        polygon_on_route=batch.polygon_on_route & (batch.polygon_layer >= 0),
        centerline=batch.route_local,
        centerline_valid=batch.route_valid,
        centerline_project=batch.route_index,
        centerline_within=None,
        light_start=no_lights,
        light_end=no_lights,
        light_edge_valid=no_lights[..., 0].bool(),
        light_box=torch.zeros(S, 0, 4, dtype=f64, device=device),
        light_active=torch.zeros(S, 0, M.NUM_STATES, dtype=torch.bool, device=device),
    )


def agent_context(
    ctx: M.MetricContext,
    pose_local: Tensor,
    size_m: Tensor,
    present: Tensor,
    speed_mps: Tensor,
    agent_class: Tensor,
) -> M.MetricContext:
    """``ctx`` with the agents' boxes of each row at its own frames (one "scene" per row).

    Shapes:
        pose_local [n, A, F, 3] (box centres, local frame), size_m [n, A, 3], present bool [n, A, F],
        speed_mps [n, A] (decides "stopped track"), agent_class int64 [n, A] -> fields [n, A, F]
    """
    length = size_m[:, :, None, 0].expand_as(pose_local[..., 0])
    width = size_m[:, :, None, 1].expand_as(pose_local[..., 0])
    obb = OBB.from_pose(pose_local, length, width)
    is_agent = torch.zeros_like(agent_class, dtype=torch.bool)
    for c in schema.AGENT_CLASSES:
        is_agent = is_agent | (agent_class == int(c))
    return dataclasses.replace(
        ctx,
        agent_obb=obb,
        agent_present=present,
        agent_radius=torch.hypot(size_m[..., 0], size_m[..., 1]) / 2,
        agent_is_agent=is_agent,
        agent_stopped=~is_agent | (speed_mps <= STOPPED_EGO_SPEED_MPS),
    )


def step_checks(
    states: Tensor,
    scenario: Tensor,
    ctx: M.MetricContext,
    *,
    agent_pose: Tensor,
    agent_velocity: Tensor,
    agent_present: Tensor,
    size_m: Tensor,
    agent_class: Tensor,
    contacted: Tensor,
) -> dict[str, Tensor]:
    """NC, DAC and TTC of the states executed in one replanning step, and what the episode keeps.

    Args:
        states: the executed ego states ``[n, W, 11]``, x and y in the local frame of ``ctx``.
        scenario: each row's scenario in ``ctx`` ``[n]``.
        agent_pose, agent_velocity, agent_present: the agents' boxes at the same frames ``[n, A, W, 3]``,
            ``[n, A, W, 2]`` and ``[n, A, W]`` (local frame).
        size_m, agent_class: ``[n, A, 3]``, ``[n, A]``.
        contacted: tracks that touched the ego earlier in the episode ``[n, A]`` (their first contact
            decided already).

    Returns:
        ``nc``, ``dac``, ``ttc`` [n]; ``contact`` bool [n, A] (tracks touched in this step);
        ``oncoming`` bool [n, W]; ``center`` [n, W, 2] (box centres)
    """
    n, W = states.shape[:2]
    device = states.device
    rows = torch.arange(n, device=device)
    ego = geometry.ego_obb(states[..., :3])  # fields [n, W]
    areas, _, rear_inter = M.ego_areas(states, scenario, ctx, ego=ego)
    speed0 = torch.linalg.vector_norm(agent_velocity[:, :, 0], dim=-1)
    actx = agent_context(ctx, agent_pose, size_m, agent_present & ~contacted[..., None], speed0, agent_class)
    contacts = M.ego_contacts(ego, rows, actx)
    nc, _ = M.no_at_fault_collision(states, areas, rows, actx, ego=ego, contacts=contacts)
    contact = torch.zeros_like(contacted)
    contact[contacts[0], contacts[2]] = True
    # TTC: one row per executed state, against the agents moved at constant velocity from that state
    offsets = torch.arange(_TTC_FRAMES, dtype=states.dtype, device=device) * DT_S  # [10]
    moved = agent_pose[:, :, :, None, :].clone()  # [n, A, W, 1, 3]
    moved = moved.expand(-1, -1, -1, _TTC_FRAMES, -1).clone()
    moved[..., :2] = moved[..., :2] + agent_velocity[:, :, :, None, :] * offsets[:, None]
    A = agent_pose.shape[1]
    per_state = moved.permute(0, 2, 1, 3, 4).reshape(n * W, A, _TTC_FRAMES, 3)
    present = agent_present.permute(0, 2, 1).reshape(n * W, A, 1).expand(-1, -1, _TTC_FRAMES)
    tctx = agent_context(
        ctx,
        per_state,
        size_m.repeat_interleave(W, 0),
        present,
        speed0.repeat_interleave(W, 0),
        agent_class.repeat_interleave(W, 0),
    )
    ttc_rows, _ = M.time_to_collision(
        states.reshape(n * W, 1, -1),
        areas.reshape(n * W, 1, -1),
        rear_inter.reshape(n * W, 1),
        torch.arange(n * W, device=device),
        tctx,
    )
    ttc = ttc_rows.reshape(n, W).amin(-1)
    return {
        "nc": nc,
        "dac": M.drivable_area(areas),
        "ttc": ttc,
        "contact": contact,
        "oncoming": areas[..., M.EgoAreaIndex.ONCOMING_TRAFFIC],
        "center": torch.stack([ego.cx, ego.cy], -1),
    }

"""PDM-Closed's own view of a scene (``PDMObservation.update``): current detections, forecast, red lights.

This is not the evaluation observation of the scorer. Only the objects present at t0 are used:

* objects farther than 100 m (centre to ego box centre) are dropped; the nearest 50 vehicles,
  25 pedestrians, 10 bicycles and 50 static objects are kept;
* agents move at constant speed along their box axis (backwards when the velocity points backwards);
  static objects stay; the forecast is sampled every 2 steps (k = 0, 2, ..., 50) and step i reads
  sample ``i // 2`` (odd steps reuse the preceding even frame);
* every light that is red at t0 on an on-route lane connector is an obstacle (its polygon) in every frame;
* objects whose box intersects the ego footprint at t0, and red lights whose polygon contains the
  footprint, are ignored from the start (``collided_track_ids``).

Example:
    >>> import torch
    >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
    >>> from explorevla_rl.planning.observation import build_observation
    >>> s = Scene.blank(num_agents=1)
    >>> s.agent_present[:] = True
    >>> s.agent_pose[0, :, 0] = 20.0
    >>> s.agent_size_m[0] = torch.tensor([4.0, 2.0, 1.5], dtype=torch.float64)
    >>> s.agent_velocity_mps[0, :, 0] = 5.0
    >>> obs = build_observation(stack_scenes([s]))
    >>> obs.box_center_xy.shape, obs.box_center_xy[0, 0, 1].tolist(), obs.box_valid.tolist()
    (torch.Size([1, 1, 26, 2]), [21.0, 0.0], [[True]])
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from explorevla_rl import schema
from explorevla_rl.planning import functional as F
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.scoring.geometry import EGO_REAR_AXLE_TO_CENTER_M, ego_footprint

__all__ = ["MAP_RADIUS_M", "NUM_SAMPLES", "PlannerObservation", "build_observation", "scoring_scene"]

MAP_RADIUS_M = 100.0
SAMPLE_STEP = 2  # forecast resolution in 0.1 s steps
NUM_SAMPLES = 26  # samples k = 0, 2, ..., 50
NUM_FRAMES = 51  # steps 0..50 read sample i // 2
DT_S = 0.1  # PDM-Closed's planning step (its proposals and output are sampled at 0.1 s)
_SENSOR_FIELDS = {
    "camera_image": (0, 3, 0, 0),
    "camera_depth_m": (0, 0, 0),
    "future_image": (0, 3, 0, 0),
    "future_depth_m": (0, 0, 0),
}
_SENSOR_DTYPES = {
    "camera_image": torch.uint8,
    "camera_depth_m": torch.float32,
    "future_image": torch.uint8,
    "future_depth_m": torch.float32,
}
#: nearest objects kept per group: vehicles, pedestrians, bicycles, everything else (static)
GROUP_CAPS = (50, 25, 10, 50)


@dataclass
class PlannerObservation:
    """Obstacles of a batch of scenes as PDM-Closed sees them (global frame, float64).

    Shapes:
        box_center_xy [B, A, 26, 2] (forecast samples k = 0, 2, ..., 50); box_heading_rad [B, A];
        box_half_extent_m [B, A, 2] (half length, half width); box_valid bool [B, A] (kept, not ignored);
        box_is_agent bool [B, A]; box_speed_mps [B, A];
        light_xy [B, L, V, 2]; light_num_vertices int64 [B, L]; light_valid bool [B, L] (red at t0, on
        route, not ignored)

    Example:
        >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
        >>> obs = build_observation(stack_scenes([Scene.blank(num_agents=2)]))
        >>> obs.num_boxes, obs.box_corners(0).shape, obs.box_valid.tolist()  # blank agents are absent
        (2, torch.Size([1, 2, 4, 2]), [[False, False]])
    """

    box_center_xy: Tensor
    box_heading_rad: Tensor
    box_half_extent_m: Tensor
    box_valid: Tensor
    box_is_agent: Tensor
    box_speed_mps: Tensor
    light_xy: Tensor
    light_num_vertices: Tensor
    light_valid: Tensor

    @property
    def num_boxes(self) -> int:
        return self.box_valid.shape[1]

    def box_corners(self, sample: int) -> Tensor:
        """Box corners at forecast sample ``sample`` (step ``2 * sample``). Returns [B, A, 4, 2]."""
        return box_corners(self.box_center_xy[:, :, sample], self.box_heading_rad, self.box_half_extent_m)


def box_corners(center_xy: Tensor, heading_rad: Tensor, half_extent_m: Tensor) -> Tensor:
    """Corners FL, RL, RR, FR of boxes.

    Shapes:
        center_xy [..., 2], heading_rad [...], half_extent_m [..., 2] -> [..., 4, 2]
    """
    cos, sin = torch.cos(heading_rad)[..., None], torch.sin(heading_rad)[..., None]
    signs = center_xy.new_tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # [4, 2]
    lon = signs[:, 0] * half_extent_m[..., None, 0]  # [..., 4]
    lat = signs[:, 1] * half_extent_m[..., None, 1]
    x = center_xy[..., None, 0] + lon * cos - lat * sin
    y = center_xy[..., None, 1] + lon * sin + lat * cos
    return torch.stack([x, y], -1)


def _group_of(agent_class: Tensor) -> Tensor:
    group = torch.full_like(agent_class, 3)
    for g, cls in enumerate(
        (schema.AgentClass.VEHICLE, schema.AgentClass.PEDESTRIAN, schema.AgentClass.BICYCLE)
    ):
        group = torch.where(agent_class == int(cls), torch.full_like(group, g), group)
    return group


def _nearest_per_group(dist_m: Tensor, group: Tensor, keep: Tensor) -> Tensor:
    """Keep the nearest ``GROUP_CAPS[g]`` objects of each group. dist_m, group, keep [B, A] -> bool [B, A]."""
    out = torch.zeros_like(keep)
    for g, cap in enumerate(GROUP_CAPS):
        key = torch.where(keep & (group == g), dist_m, torch.full_like(dist_m, float("inf")))
        rank = torch.argsort(torch.argsort(key, dim=-1, stable=True), dim=-1, stable=True)
        out = out | ((rank < cap) & torch.isfinite(key))
    return out


def build_observation(scenes) -> PlannerObservation:
    """The planner observation of scenes ``[B]`` (a `Scene` batch), from their t0 detections and lights."""
    ego = scenes.ego_pose[:, -1]  # [B, 3]
    ego_center = ego[:, :2] + EGO_REAR_AXLE_TO_CENTER_M * torch.stack(
        [torch.cos(ego[:, 2]), torch.sin(ego[:, 2])], -1
    )
    present = scenes.agent_present[:, :, 0] & scenes.agent_valid  # [B, A]
    pose0 = scenes.agent_pose[:, :, 0]  # [B, A, 3]
    vel0 = scenes.agent_velocity_mps[:, :, 0]  # [B, A, 2]
    size = scenes.agent_size_m[..., :2]
    finite = torch.cat([pose0, vel0, size], -1).isfinite().all(-1)
    bad = (present & ~finite).nonzero().tolist()
    if bad:
        b, a = bad[0]
        raise ValueError(
            f"scene {scenes.token[b]!r} (batch index {b}): agent {a} is present at t0 with a non-finite "
            f"pose, velocity or size ({len(bad)} such agents in the batch); fix Scene.agent_pose / "
            "agent_velocity_mps / agent_size_m or mark the agent absent (agent_present)"
        )
    # absent agents are zeroed so that padding never reaches the geometry
    pose0 = torch.where(present[..., None], pose0, torch.zeros_like(pose0))
    vel0 = torch.where(present[..., None], vel0, torch.zeros_like(vel0))
    size = torch.where(present[..., None], size, torch.zeros_like(size))
    dist = torch.linalg.vector_norm(pose0[..., :2] - ego_center[:, None], dim=-1)
    keep = present & (dist <= MAP_RADIUS_M)
    keep = _nearest_per_group(dist, _group_of(scenes.agent_class), keep)
    is_agent = torch.zeros_like(keep)
    for cls in schema.AGENT_CLASSES:
        is_agent = is_agent | (scenes.agent_class == int(cls))
    times = torch.arange(NUM_SAMPLES, device=ego.device, dtype=ego.dtype) * (SAMPLE_STEP * DT_S)
    moving = torch.where(is_agent[..., None], vel0, torch.zeros_like(vel0))
    centers = F.forecast_centers(pose0[..., :2], pose0[..., 2], moving, times)  # [B, A, 26, 2]
    half = size / 2.0
    # objects touching the ego footprint at t0 are ignored from the start
    ego_corners, _ = ego_footprint(ego)  # [B, 4, 2]
    corners0 = box_corners(pose0[..., :2], pose0[..., 2], half)  # [B, A, 4, 2]
    A = corners0.shape[1]
    four = torch.full((1,), 4, dtype=torch.int64, device=ego.device)
    touching = F.polygon_distance(ego_corners[:, None].expand(-1, A, 4, 2), four, corners0, four) <= 0.0
    box_valid = keep & ~touching
    # red on-route lights at t0
    Q, V = scenes.polygon_xy.shape[1], scenes.polygon_xy.shape[2]
    L = scenes.light_polygon_index.shape[1]
    B = ego.shape[0]
    if L and Q:
        li = scenes.light_polygon_index.clamp(min=0, max=Q - 1)
        light_xy = torch.gather(scenes.polygon_xy, 1, li[..., None, None].expand(B, L, V, 2))
        light_nv = torch.gather(scenes.polygon_num_vertices, 1, li)
        on_route = torch.gather(scenes.polygon_on_route, 1, li)
        light_ok = (
            scenes.light_valid
            & scenes.light_red[:, :, 0]
            & on_route
            & (scenes.light_polygon_index >= 0)
            & (light_nv >= 3)
        )
        # keep only the vertices light polygons use (the map's largest polygon sets the padded size)
        light_nv = torch.where(light_ok, light_nv, torch.zeros_like(light_nv))
        light_xy = light_xy[:, :, : max(int(light_nv.max()), 1)]
        within = F.points_in_polygon(ego_corners[:, None].expand(-1, L, 4, 2), light_xy, light_nv).all(-1)
        light_ok = light_ok & ~within
    else:
        light_xy = scenes.polygon_xy.new_zeros(B, L, max(V, 1), 2)
        light_nv = torch.zeros(B, L, dtype=torch.int64, device=ego.device)
        light_ok = torch.zeros(B, L, dtype=torch.bool, device=ego.device)
    return PlannerObservation(
        box_center_xy=centers,
        box_heading_rad=pose0[..., 2],
        box_half_extent_m=half,
        box_valid=box_valid,
        box_is_agent=is_agent,
        box_speed_mps=torch.linalg.vector_norm(vel0, dim=-1),
        light_xy=light_xy,
        light_num_vertices=light_nv,
        light_valid=light_ok,
    )


def scoring_scene(scenes, obs: PlannerObservation):
    """The scenes with their agents and lights replaced by the planner observation, for the proposal scorer.

    Map, route and ego fields are shared with ``scenes`` (not copied); camera fields are left empty.

    Agents: the kept, non-ignored t0 detections, posed at their forecast with step i reading sample
    ``i // 2``, velocity frozen at t0 (the first appearance decides "stopped"). Lights: the t0 status held
    over all frames (the scorer keeps only red on-route ones).
    """
    frame_sample = torch.arange(NUM_FRAMES, device=obs.box_center_xy.device) // SAMPLE_STEP  # [51]
    centers = obs.box_center_xy[:, :, frame_sample]  # [B, A, 51, 2]
    heading = obs.box_heading_rad[..., None, None].expand(*centers.shape[:-1], 1)
    B = centers.shape[0]
    values = {}
    for field in dataclasses.fields(Scene):
        if field.name in _SENSOR_FIELDS:  # not read by the scorer: empty, so nothing is copied
            shape, dtype = _SENSOR_FIELDS[field.name], _SENSOR_DTYPES[field.name]
            values[field.name] = torch.zeros(B, *shape, dtype=dtype, device=centers.device)
        elif field.type in ("str", "list", str, list):  # identity strings, tokens: not read by the scorer
            values[field.name] = None
        else:
            values[field.name] = getattr(scenes, field.name)
    values.update(
        agent_pose=torch.cat([centers, heading], -1),
        agent_present=obs.box_valid[..., None].expand(*centers.shape[:-1]).clone(),
        agent_velocity_mps=scenes.agent_velocity_mps[:, :, :1].expand(-1, -1, NUM_FRAMES, -1).clone(),
        agent_valid=obs.box_valid.clone(),
        light_red=scenes.light_red[:, :, :1].expand(-1, -1, NUM_FRAMES).clone(),
    )
    return Scene(**values, batch_size=[B])

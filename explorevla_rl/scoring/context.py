"""`MetricContext`: the per-scene data the PDM sub-metrics read, and `build_context`, which prepares it.

A batch of scenes ``[B]`` is turned once into local-frame (global minus the scene origin, float64) tensors:
agent boxes with their presence per frame, the map polygons with their edge strips, the centerline's
polyline indexes and the on-route red lights. The metrics (`metrics.py`, `collisions.py`, `area_flags.py`)
read it through a per-row ``scene_index``; this file imports none of them, so each imports it downward.

Example:
    >>> from explorevla_rl.scenes.scene import stack_scenes
    >>> from explorevla_rl.scenes.synthetic import generate_scene
    >>> from explorevla_rl.scoring.context import build_context
    >>> scene = generate_scene(seed=0, road_type="straight", image_hw=(8, 8))
    >>> ctx = build_context(stack_scenes([scene] * 2), version="v2")
    >>> ctx.origin.shape, ctx.agent_present.shape[-1]  # F = 41 frames in v2
    (torch.Size([2, 2]), 41)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from explorevla_rl import schema
from explorevla_rl.scoring import area_polygons, geometry
from explorevla_rl.scoring.geometry import OBB
from explorevla_rl.scoring.polyline import PolylineIndex
from explorevla_rl.scoring.simulation import NUM_STEPS

__all__ = ["CONTEXT_FRAMES", "NUM_STATES", "MetricContext", "build_context"]

NUM_STATES = NUM_STEPS + 1  # states of a row: t0 and 40 steps of DT_S
PROJECT_GROUP, WITHIN_GROUP = 8, 4  # centerline segments per group: progress projection, LK distance
CONTEXT_FRAMES = {"v1": 51, "v2": 41}  # v1 observation 0..5 s, v2 0..4 s
STOPPED_EGO_SPEED_MPS = 5e-2  # NC: ego (and track) stopped at <= 0.05 m/s


@dataclass
class MetricContext:
    """Per-scene data the metrics read, prepared once per batch of scenes (local frame, float64).

    Shapes:
        origin [B, 2]; agent_obb fields [B, A, F]; agent_present bool [B, A, F]; agent_radius [B, A];
        agent_is_agent, agent_stopped bool [B, A]; polygons: `area_polygons.PolygonSet`;
        polygon_layer int64 [B, Q];
        polygon_on_route bool [B, Q]; centerline [B, C, 2]; centerline_valid bool [B, C];
        centerline_project / centerline_within: `PolylineIndex` of the centerline for progress / LK
        (None without a centerline; within: v2 only); start_progress_m [B] or None: the arc length of the
        step-0 box centre, shared by every row of a scene (set by the scorer, which knows that state);
        light_start / light_end [B, L, V, 2]; light_edge_valid bool [B, L, V]; light_box [B, L, 4];
        light_active bool [B, L, 41]

    Example:
        >>> from explorevla_rl.scenes.scene import stack_scenes
        >>> from explorevla_rl.scenes.synthetic import generate_scene
        >>> scene = generate_scene(seed=0, road_type="straight", image_hw=(8, 8))
        >>> ctx = build_context(stack_scenes([scene] * 2), version="v1")
        >>> ctx.origin.shape, ctx.polygon_layer.shape[0], ctx.agent_present.shape[-1]  # F = 51 frames in v1
        (torch.Size([2, 2]), 2, 51)
    """

    version: str
    origin: torch.Tensor
    agent_obb: OBB
    agent_present: torch.Tensor
    agent_radius: torch.Tensor
    agent_is_agent: torch.Tensor
    agent_stopped: torch.Tensor
    polygons: area_polygons.PolygonSet
    polygon_layer: torch.Tensor
    polygon_on_route: torch.Tensor
    centerline: torch.Tensor
    centerline_valid: torch.Tensor
    centerline_project: PolylineIndex | None
    centerline_within: PolylineIndex | None
    light_start: torch.Tensor
    light_end: torch.Tensor
    light_edge_valid: torch.Tensor
    light_box: torch.Tensor
    light_active: torch.Tensor
    start_progress_m: torch.Tensor | None = None



def build_context(scenes, *, version: str, summarise: bool = True) -> MetricContext:
    """Prepare the per-scene tensors of a batch of scenes ``[B]`` for ``version`` ("v1" or "v2").

    ``summarise=False`` leaves the polygon strips' summaries to the queries (`area_polygons.PolygonSet`):
    cheaper for a context used by one call.

    v2 removes every track whose frame-0 box intersects the initial ego box (log-replay traffic); the
    collision classification reads each track's first appearance within the version's frames.
    """
    if version not in CONTEXT_FRAMES:
        raise ValueError(f"version must be 'v1' or 'v2', got {version!r}")
    F = CONTEXT_FRAMES[version]
    origin = scenes.ego_pose[:, -1, :2].clone()  # [B, 2]
    B = origin.shape[0]
    shift = origin[:, None, None, :]
    # agents
    pose = scenes.agent_pose[:, :, :F].clone()  # [B, A, F, 3]
    pose[..., :2] = pose[..., :2] - shift
    size = scenes.agent_size_m  # [B, A, 3]
    obb = OBB.from_pose(
        pose, size[:, :, None, 0].expand_as(pose[..., 0]), size[:, :, None, 1].expand_as(pose[..., 0])
    )
    obb = OBB(*(x.contiguous() for x in (obb.cx, obb.cy, obb.cos, obb.sin, obb.half_length, obb.half_width)))
    present = scenes.agent_present[:, :, :F] & scenes.agent_valid[:, :, None]
    if version == "v2" and present.shape[1]:
        ego0 = geometry.ego_obb(torch.cat([torch.zeros_like(origin), scenes.ego_pose[:, -1, 2:]], -1))  # [B]
        first = OBB(
            obb.cx[:, :, 0],
            obb.cy[:, :, 0],
            obb.cos[:, :, 0],
            obb.sin[:, :, 0],
            obb.half_length[:, :, 0],
            obb.half_width[:, :, 0],
        )
        ego0b = OBB(
            ego0.cx[:, None],
            ego0.cy[:, None],
            ego0.cos[:, None],
            ego0.sin[:, None],
            ego0.half_length,
            ego0.half_width,
        )
        overlap = geometry.obb_intersects(ego0b, first) & present[:, :, 0]
        present = present & ~overlap[:, :, None]
    first_idx = present.to(torch.int64).argmax(-1)  # [B, A] first appearance
    vel = torch.gather(
        scenes.agent_velocity_mps[:, :, :F], 2, first_idx[..., None, None].expand(-1, -1, 1, 2)
    )
    speed = torch.hypot(vel[..., 0, 0], vel[..., 0, 1])
    cls = scenes.agent_class
    is_agent = torch.zeros_like(cls, dtype=torch.bool)
    for c in schema.AGENT_CLASSES:
        is_agent = is_agent | (cls == int(c))
    stopped = ~is_agent | (speed <= STOPPED_EGO_SPEED_MPS)
    radius = torch.hypot(size[..., 0], size[..., 1]) / 2.0
    # polygons
    Q = scenes.polygon_xy.shape[1]
    poly_xy = scenes.polygon_xy  # global; shifted to the local frame vertex by vertex where used
    poly_valid = scenes.polygon_layer >= 0
    polygons = area_polygons.PolygonSet.build(
        poly_xy, scenes.polygon_num_vertices, poly_valid, origin=origin, summarise=summarise
    )
    # centerline
    centerline = scenes.centerline[..., :2] - origin[:, None, :]
    has_line = centerline.shape[1] >= 2
    line_project = (
        PolylineIndex.build(centerline, scenes.centerline_valid, PROJECT_GROUP) if has_line else None
    )
    line_within = (
        PolylineIndex.build(centerline, scenes.centerline_valid, WITHIN_GROUP)
        if has_line and version == "v2"
        else None
    )
    # traffic lights: on-route red lane connectors
    L = scenes.light_polygon_index.shape[1]
    V = poly_xy.shape[2]
    li = scenes.light_polygon_index.clamp(min=0, max=max(Q - 1, 0))  # [B, L]
    if L and Q:
        lxy = torch.gather(poly_xy, 1, li[..., None, None].expand(B, L, V, 2)) - origin[:, None, None, :]
        lnv = torch.gather(scenes.polygon_num_vertices, 1, li)
        on_route = torch.gather(scenes.polygon_on_route, 1, li)
    else:
        lxy = poly_xy.new_zeros(B, L, V, 2)
        lnv = torch.zeros(B, L, dtype=torch.int64, device=origin.device)
        on_route = torch.zeros(B, L, dtype=torch.bool, device=origin.device)
    # light polygons only need their real vertices: cut the padding shared by all of them
    V = min(max(int(lnv.max()), 1), V) if lnv.numel() else V
    lxy = lxy[:, :, :V]  # [B, L, V', 2]
    idx = torch.arange(V, device=origin.device)
    nxt = torch.where(idx + 1 < lnv[..., None], idx + 1, torch.zeros_like(idx))
    lend = torch.gather(lxy, 2, nxt[..., None].expand(B, L, V, 2))
    ledge_ok = idx < lnv[..., None]
    inf = torch.tensor(float("inf"), dtype=lxy.dtype, device=lxy.device)
    lo = torch.where(ledge_ok[..., None], lxy, inf).amin(2)
    hi = torch.where(ledge_ok[..., None], lxy, -inf).amax(2)
    active = scenes.light_red[:, :, :NUM_STATES] & (scenes.light_valid & on_route & (lnv > 0))[..., None]
    return MetricContext(
        version=version,
        origin=origin,
        agent_obb=obb,
        agent_present=present,
        agent_radius=radius,
        agent_is_agent=is_agent,
        agent_stopped=stopped,
        polygons=polygons,
        polygon_layer=scenes.polygon_layer,
        polygon_on_route=scenes.polygon_on_route & poly_valid,
        centerline=centerline,
        centerline_valid=scenes.centerline_valid,
        centerline_project=line_project,
        centerline_within=line_within,
        light_start=lxy,
        light_end=lend,
        light_edge_valid=ledge_ok,
        light_box=torch.cat([lo, hi], -1),
        light_active=active,
    )

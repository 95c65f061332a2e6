"""Tiny hand-built scenes for the planner tests: one straight road along +x, the ego at the origin.

The road is a 10 m wide roadblock from x = -50 m to x = 350 m with one on-route lane (|y| <= 2 m); the
route centerline runs along y = 0 with a vertex every metre. Objects and red lights are added by the
tests. ``origin`` shifts everything (global coordinates far from 0 exercise float64).
"""

from __future__ import annotations

import torch

from explorevla_rl import schema
from explorevla_rl.scenes.scene import Scene

F64 = torch.float64
ROAD_START_M, ROAD_END_M = -50.0, 350.0


def _rect(x0: float, x1: float, y0: float, y1: float) -> torch.Tensor:
    return torch.tensor([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=F64)


def straight_road(
    *,
    speed_mps: float = 5.0,
    objects: list[dict] | None = None,
    red_light_x_m: tuple[float, float] | None = None,
    light_is_red: bool = True,
    origin: tuple[float, float] = (0.0, 0.0),
    token: str = "road",
) -> Scene:
    """A straight road scene.

    ``objects``: dicts with ``x``, ``y`` (box centre, m), optional ``heading``, ``length``, ``width``,
    ``speed`` (along the heading, m/s) and ``cls`` (`schema.AgentClass`, default VEHICLE).
    ``red_light_x_m``: an on-route lane connector spanning that x range (|y| <= 2 m) with a traffic light.
    """
    objects = objects or []
    num_polygons = 3 if red_light_x_m is not None else 2
    C = int(ROAD_END_M - ROAD_START_M) + 1
    s = Scene.blank(
        num_agents=len(objects),
        num_polygons=num_polygons,
        num_centerline=C,
        num_lights=1 if red_light_x_m is not None else 0,
        token=token,
    )
    ox, oy = origin
    shift = torch.tensor([ox, oy], dtype=F64)
    s.polygon_xy[0] = _rect(ROAD_START_M, ROAD_END_M, -5.0, 5.0) + shift
    s.polygon_layer[0] = int(schema.MapLayer.ROADBLOCK)
    s.polygon_xy[1] = _rect(ROAD_START_M, ROAD_END_M, -2.0, 2.0) + shift
    s.polygon_layer[1] = int(schema.MapLayer.LANE)
    s.polygon_on_route[1] = True
    if red_light_x_m is not None:
        s.polygon_xy[2] = _rect(red_light_x_m[0], red_light_x_m[1], -2.0, 2.0) + shift
        s.polygon_layer[2] = int(schema.MapLayer.LANE_CONNECTOR)
        s.polygon_on_route[2] = True
        s.light_polygon_index[0] = 2
        s.light_red[0] = light_is_red
    x = torch.linspace(ROAD_START_M, ROAD_END_M, C, dtype=F64)
    s.centerline = torch.stack([x + ox, torch.full_like(x, oy), torch.zeros_like(x)], -1)
    s.ego_time_us = torch.tensor([-1_500_000, -1_000_000, -500_000, 0], dtype=torch.int64) + 10_000_000
    s.timestamp_us = s.ego_time_us[-1].clone()
    for k in range(4):
        back = (3 - k) * 0.5 * speed_mps
        s.ego_pose[k] = torch.tensor([ox - back, oy, 0.0], dtype=F64)
    s.ego_velocity_mps[:, 0] = speed_mps
    for i, obj in enumerate(objects):
        heading = float(obj.get("heading", 0.0))
        speed = float(obj.get("speed", 0.0))
        t = torch.arange(schema.NUM_CONTEXT_FRAMES, dtype=F64) * 0.1
        cos, sin = torch.cos(torch.tensor(heading, dtype=F64)), torch.sin(torch.tensor(heading, dtype=F64))
        s.agent_pose[i, :, 0] = obj["x"] + ox + speed * cos * t
        s.agent_pose[i, :, 1] = obj["y"] + oy + speed * sin * t
        s.agent_pose[i, :, 2] = heading
        s.agent_velocity_mps[i, :, 0] = speed * cos
        s.agent_velocity_mps[i, :, 1] = speed * sin
        s.agent_size_m[i] = torch.tensor([obj.get("length", 4.5), obj.get("width", 2.0), 1.5], dtype=F64)
        s.agent_class[i] = int(obj.get("cls", schema.AgentClass.VEHICLE))
        s.agent_present[i] = True
    s.validate()
    return s

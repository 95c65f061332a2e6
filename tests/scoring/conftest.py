"""Factories for the scorer tests: the public parity cases and a tiny hand-built straight road."""

from __future__ import annotations

import os

import pytest
import torch

from explorevla_rl import schema
from explorevla_rl.scenes.parity_cases import case_proposals, case_to_scene, load_cases
from explorevla_rl.scenes.scene import Scene, stack_scenes

F64 = torch.float64
ASSET = os.path.join(os.path.dirname(__file__), os.pardir, "assets", "pdm_cases_public.jsonl.gz")
LANE_W = 3.5


@pytest.fixture(scope="session")
def public_cases() -> list[dict]:
    return list(load_cases(ASSET))


def _rect(x0, x1, y0, y1):
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def road_scene(
    *,
    heading: float = 0.0,
    agents: list[dict] | None = None,
    red_light: bool | None = None,
    intersection: tuple[float, float] | None = None,
    speed_mps: float = 5.0,
) -> Scene:
    """A straight two-lane road along +x (rotated by ``heading``), the ego at the origin in the right lane.

    Lanes: ``y in [-1.75, 1.75]`` (on route) and ``[1.75, 5.25]`` (not on route); one roadblock covers
    both, from x = -60 to 160. The centerline runs along y = 0. ``red_light`` adds an on-route lane
    connector over x in [30, 40] (red when True, green when False). ``intersection`` adds an
    intersection polygon over that x range and both lanes. Agents: dicts with ``cls``, ``x``, ``y``,
    ``vx`` (road frame, constant velocity), ``length``, ``width``.
    """
    polys = [
        ("rb", "ROADBLOCK", _rect(-60, 160, -1.75, 5.25)),
        ("lane0", "LANE", _rect(-60, 160, -1.75, 1.75)),
        ("lane1", "LANE", _rect(-60, 160, 1.75, 5.25)),
    ]
    if red_light is not None:
        polys.append(("lc", "LANE_CONNECTOR", _rect(30, 40, -1.75, 1.75)))
    if intersection is not None:
        polys.append(("ix", "INTERSECTION", _rect(intersection[0], intersection[1], -1.75, 5.25)))
    agents = agents or []
    nv = max(len(p[2]) for p in polys)
    scene = Scene.blank(
        num_agents=len(agents),
        num_polygons=len(polys),
        num_vertices=nv,
        num_centerline=221,
        num_lights=0 if red_light is None else 1,
        num_reference=8,
        token="road",
    )
    c, s = torch.cos(torch.tensor(heading, dtype=F64)), torch.sin(torch.tensor(heading, dtype=F64))

    def rot(xy):
        xy = torch.as_tensor(xy, dtype=F64)
        return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)

    for q, (tok, layer, ring) in enumerate(polys):
        scene.polygon_xy[q] = rot(ring)
        scene.polygon_layer[q] = int(schema.MapLayer[layer])
        scene.polygon_on_route[q] = tok in ("lane0", "lc")
    scene.polygon_tokens = [p[0] for p in polys]
    xs = torch.arange(-60.0, 161.0, dtype=F64)
    scene.centerline = torch.cat(
        [rot(torch.stack([xs, torch.zeros_like(xs)], -1)), torch.full((len(xs), 1), heading, dtype=F64)], -1
    )
    t = torch.arange(schema.NUM_CONTEXT_FRAMES, dtype=F64) * 0.1
    for a, ag in enumerate(agents):
        scene.agent_class[a] = int(schema.AgentClass[ag.get("cls", "VEHICLE")])
        scene.agent_size_m[a] = torch.tensor([ag.get("length", 4.0), ag.get("width", 2.0), 1.5], dtype=F64)
        xy = torch.stack([ag["x"] + ag.get("vx", 0.0) * t, torch.full_like(t, ag.get("y", 0.0))], -1)
        scene.agent_pose[a, :, :2] = rot(xy)
        scene.agent_pose[a, :, 2] = heading
        scene.agent_velocity_mps[a] = rot(torch.tensor([ag.get("vx", 0.0), 0.0], dtype=F64)).expand(len(t), 2)
        scene.agent_present[a] = True
    if red_light is not None:
        scene.light_polygon_index[0] = 3
        scene.light_red[0] = bool(red_light)
    scene.ego_time_us = torch.tensor([8_500_000, 9_000_000, 9_500_000, 10_000_000])
    scene.timestamp_us = torch.tensor(10_000_000)
    hist_t = torch.tensor([-1.5, -1.0, -0.5, 0.0], dtype=F64)
    scene.ego_pose = torch.cat(
        [
            rot(torch.stack([speed_mps * hist_t, torch.zeros(4, dtype=F64)], -1)),
            torch.full((4, 1), heading, dtype=F64),
        ],
        -1,
    )
    scene.ego_velocity_mps = torch.tensor([[speed_mps, 0.0]] * 4, dtype=F64)
    poses = torch.stack(
        [
            speed_mps * 0.5 * torch.arange(1, 9, dtype=F64),
            torch.zeros(8, dtype=F64),
            torch.zeros(8, dtype=F64),
        ],
        -1,
    )
    scene.reference_poses = poses.clone()
    scene.reference_interval_s = torch.tensor(0.5, dtype=F64)
    scene.expert_poses = poses.clone()
    scene.has_expert = torch.tensor(True)
    scene.source = "parity_case"
    scene.validate()
    return scene


def states_along(
    x_m, y_m=0.0, *, speed_mps=None, heading: float = 0.0, road_heading: float = 0.0
) -> torch.Tensor:
    """Hand-made simulated states ``[1, 41, 11]`` (local frame = global here, the ego starts at the origin).

    ``x_m`` / ``y_m`` are road-frame positions per step (scalars broadcast); the speed defaults to the
    finite difference of x.
    """
    x = torch.as_tensor(x_m, dtype=F64).expand(41).clone()
    y = torch.as_tensor(y_m, dtype=F64).expand(41).clone()
    states = torch.zeros(1, 41, 11, dtype=F64)
    c, s = torch.cos(torch.tensor(road_heading, dtype=F64)), torch.sin(torch.tensor(road_heading, dtype=F64))
    states[0, :, 0] = c * x - s * y
    states[0, :, 1] = s * x + c * y
    states[0, :, 2] = (
        torch.remainder(torch.tensor(heading + road_heading, dtype=F64) + torch.pi, 2 * torch.pi) - torch.pi
    )
    if speed_mps is None:
        v = torch.cat([(x[1:] - x[:-1]) / 0.1, (x[-1:] - x[-2:-1]) / 0.1])
    else:
        v = torch.as_tensor(speed_mps, dtype=F64).expand(41)
    states[0, :, 3] = v
    return states


def batch(*scenes: Scene) -> Scene:
    return stack_scenes(list(scenes))


@pytest.fixture
def road():
    """The `road_scene` factory."""
    return road_scene


@pytest.fixture
def along():
    """The `states_along` factory."""
    return states_along


@pytest.fixture(scope="session")
def small(public_cases):
    """Six cases (8 x 0.5 s proposals only), with an agent, a static object, a red light."""
    picked = [c for c in public_cases if all(p["sampling"]["num_poses"] == 8 for p in c["proposals"])]
    kinds = {}
    for c in picked:
        kinds.setdefault(c["scene_type"], c)
    cases = [
        kinds[k] for k in ("lead_vehicle", "static_obstacle", "red_light", "offroad", "curve", "comfort")
    ]
    group = case_proposals(cases)[0]
    return stack_scenes([case_to_scene(c) for c in cases]), group.poses, group.prev_poses, cases

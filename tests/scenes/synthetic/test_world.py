import dataclasses

import numpy as np
import pytest
import shapely
import torch
from shapely.geometry import Polygon

from explorevla_rl import schema
from explorevla_rl.scenes.synthetic.geometry import (
    REAR_AXLE_TO_CENTER_M,
    box_corners,
    boxes_overlap,
    ego_corners,
)
from explorevla_rl.scenes.synthetic.planner import plan_poses
from explorevla_rl.scenes.synthetic.world import generate_scene, on_red_connector
from explorevla_rl.schema import MapLayer

from .factories import cases, scene, world

CASES = cases()


@pytest.mark.parametrize(("seed", "road_type"), CASES)
def test_expert_stays_on_the_road_and_in_its_route_lanes(seed, road_type):
    w = world(seed, road_type)
    road = w["road"]
    drivable = shapely.union_all([Polygon(p.ring) for p in road.polygons
                                  if p.layer in schema.DRIVABLE_LAYERS])
    route_lanes = shapely.union_all([Polygon(p.ring) for p in road.polygons if p.on_route])
    for plan in (w["expert"], w["reference"]):
        poses = plan_poses(road.route, plan)[:41]  # every 10 Hz step of the 4 s horizon
        corners = ego_corners(poses)
        inside = shapely.contains_xy(drivable, corners[..., 0].ravel(), corners[..., 1].ravel())
        assert inside.all(), "the footprint leaves the drivable area"
        heading = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], -1)
        centre = poses[:, :2] + REAR_AXLE_TO_CENTER_M * heading
        assert shapely.contains_xy(route_lanes, centre[:, 0], centre[:, 1]).all()


@pytest.mark.parametrize(("seed", "road_type"), CASES)
def test_expert_motion_is_comfortable(seed, road_type):
    plan = world(seed, road_type)["expert"]
    a = plan.a_mps2
    assert ((a > -4.05) & (a < 2.40)).all()
    jerk = np.diff(a) / schema.CONTEXT_INTERVAL_S
    assert np.abs(jerk).max() <= 6.0 + 1e-9
    assert (plan.v_mps >= 0).all() and (np.diff(plan.s_m) >= -1e-12).all()
    poses = plan_poses(world(seed, road_type)["road"].route, plan)
    yaw_rate = np.diff(np.unwrap(poses[:, 2])) / schema.CONTEXT_INTERVAL_S
    assert np.abs(yaw_rate).max() < 0.95


@pytest.mark.parametrize(("seed", "road_type"), CASES)
def test_no_agent_touches_the_ego(seed, road_type):
    s = scene(seed, road_type)
    s.validate()
    ego = ego_corners(s.ego_pose[-1].numpy())
    pose = s.agent_pose[:, 0].numpy()
    size = s.agent_size_m.numpy()
    boxes = box_corners(pose[:, :2], pose[:, 2], size[:, 0], size[:, 1])
    hit = boxes_overlap(ego[None], boxes) & s.agent_present[:, 0].numpy()
    assert not hit.any()


@pytest.mark.parametrize(("seed", "road_type"), CASES)
def test_scene_fields_are_consistent(seed, road_type):
    s = scene(seed, road_type)
    s.validate()
    assert s.scene_type == road_type and s.source == "synthetic" and bool(s.has_expert)
    assert s.command_text == schema.COMMAND_TEXT[schema.Command(int(s.command))]
    assert (s.ego_time_us == s.timestamp_us + torch.tensor([-1_500_000, -1_000_000, -500_000, 0])).all()
    # history positions agree with the recorded speeds (trapezoid rule over 0.5 s)
    step = torch.linalg.norm(s.ego_pose[1:, :2] - s.ego_pose[:-1, :2], dim=-1)
    mean_v = 0.5 * (s.ego_velocity_mps[1:, 0] + s.ego_velocity_mps[:-1, 0]) * 0.5
    torch.testing.assert_close(step, mean_v, atol=0.05, rtol=0.02)
    # the reference and the expert start where the ego is and agree at t = 0.5 s roughly
    assert s.reference_poses.shape == (50, 3) and float(s.reference_interval_s) == pytest.approx(0.1)
    assert torch.linalg.norm(s.reference_poses[4, :2] - s.expert_poses[0, :2]) < 1.0
    # lights: red states exist only where there are lane connectors, and point at them
    if s.light_polygon_index.numel():
        assert (s.polygon_layer[s.light_polygon_index] == MapLayer.LANE_CONNECTOR).all()
    # the centerline heading follows its own direction
    d = s.centerline[1:, :2] - s.centerline[:-1, :2]
    heading = torch.atan2(d[:, 1], d[:, 0])
    h0, h1 = s.centerline[:-1, 2], s.centerline[1:, 2]
    mid = h0 + 0.5 * (torch.remainder(h1 - h0 + torch.pi, 2 * torch.pi) - torch.pi)
    err = torch.remainder(heading - mid + torch.pi, 2 * torch.pi) - torch.pi
    assert err.abs().max() < 0.01


@pytest.mark.parametrize("seed", range(12))
def test_expert_stops_for_red_lights(seed):
    w = world(seed, "intersection")
    road, red = w["road"], w["red_by_group"]
    stop_s, group = road.ego_stop
    for plan in (w["expert"], w["reference"]):
        assert not on_red_connector(road, plan, red[group]).any()
    if w["light_kind"] == "red":  # never past the stop line
        assert (w["expert"].s_m + 4.049 < stop_s).all()


def test_command_comes_from_the_route():
    commands = {}
    for seed in range(12):
        w = world(seed, "intersection")
        commands.setdefault(w["road"].info["turn"], set()).add(w["road"].command)
    assert commands.get("left", {schema.Command.LEFT}) == {schema.Command.LEFT}
    assert commands.get("right", {schema.Command.RIGHT}) == {schema.Command.RIGHT}
    assert commands.get("straight", {schema.Command.STRAIGHT}) == {schema.Command.STRAIGHT}
    assert len(commands) >= 2


def test_same_seed_same_scene_different_seed_different_scene():
    a = generate_scene(seed=11, road_type="intersection", image_hw=(8, 14))
    b = generate_scene(seed=11, road_type="intersection", image_hw=(8, 14))
    c = generate_scene(seed=12, road_type="intersection", image_hw=(8, 14))
    for field in dataclasses.fields(a):
        x, y = getattr(a, field.name), getattr(b, field.name)
        assert torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y, field.name
    assert a.token != c.token
    assert not torch.equal(a.ego_pose, c.ego_pose)


def test_agents_cover_every_kind_over_a_few_scenes():
    roles, classes = set(), set()
    for seed, road_type in CASES:
        s = scene(seed, road_type)
        roles |= {t.split("_", 1)[1].rsplit("_", 1)[0] for t in s.agent_tokens}
        classes |= set(s.agent_class.tolist())
    assert {"oncoming", "sidewalk"} <= roles
    assert any(r.startswith("lead") for r in roles)
    assert {int(schema.AgentClass.VEHICLE), int(schema.AgentClass.PEDESTRIAN)} <= classes


def test_unknown_road_type_is_refused():
    with pytest.raises(ValueError, match="choose one of"):
        generate_scene(seed=0, road_type="roundabout")


def test_bad_image_size_is_refused():
    with pytest.raises(ValueError, match=r"image_hw must be \(height, width\) with both >= 1, got \(0,"):
        generate_scene(seed=0, road_type="straight", image_hw=(0, 112))


@pytest.mark.parametrize(("seed", "road_type"), CASES)
def test_expert_keeps_to_the_route_centerline(seed, road_type):
    """The stored expert poses (rear axle) lie on the route centerline: it keeps its lane."""
    s = scene(seed, road_type)
    ego = s.ego_pose[-1].numpy()
    c, sn = np.cos(ego[2]), np.sin(ego[2])
    rel = s.expert_poses.numpy()
    xy = ego[:2] + np.stack([c * rel[:, 0] - sn * rel[:, 1], sn * rel[:, 0] + c * rel[:, 1]], -1)
    line = shapely.LineString(s.centerline[:, :2].numpy())
    distance = shapely.distance(shapely.points(xy), line)
    assert distance.max() < 0.05

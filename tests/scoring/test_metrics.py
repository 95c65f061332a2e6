"""Sub-metrics on hand-built edge cases (a straight two-lane road, hand-made states)."""

import math

import pytest
import torch

from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scoring import collisions
from explorevla_rl.scoring import metrics as M

F64 = torch.float64
T = torch.arange(41, dtype=F64) * 0.1


def _run(scene, states, version="v1"):
    ctx = M.build_context(stack_scenes([scene]), version=version)
    sid = torch.zeros(states.shape[0], dtype=torch.int64)
    areas, center_inter, rear_inter = M.ego_areas(states, sid, ctx)
    nc, coll = M.no_at_fault_collision(states, areas, sid, ctx)
    ttc, ttc_idx = M.time_to_collision(states, areas, rear_inter, sid, ctx)
    center, step = M.center_steps(states)
    return {
        "areas": areas,
        "nc": nc.item(),
        "coll": coll.item(),
        "ttc": ttc.item(),
        "ttc_idx": ttc_idx.item(),
        "dac": M.drivable_area(areas).item(),
        "tlc": M.traffic_light_compliance(states, sid, ctx).item(),
        "lk": M.lane_keeping(M.lane_keeping_far(center, sid, ctx), center_inter).item(),
        "ddc_v1": M.driving_direction(step, areas[..., 2]).item(),
        "ddc_v2": M.driving_direction(step, areas[..., 2] & ~center_inter).item(),
        "progress": M.progress_raw(center, sid, ctx).item(),
        "center_inter": center_inter,
    }


def test_free_drive_scores_one(road, along):
    r = _run(road(), along(5.0 * T))
    assert (r["nc"], r["dac"], r["ttc"], r["tlc"], r["lk"], r["ddc_v1"]) == (1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    assert r["progress"] == pytest.approx(20.0, abs=1e-9)
    assert not r["areas"].any()


def test_front_hit_on_a_slower_vehicle_is_at_fault(road, along):
    # lead vehicle (centre 12 m ahead, 1 m/s): the ego front bumper reaches it
    scene = road(agents=[{"x": 12.0, "vx": 1.0}])
    r = _run(scene, along(5.0 * T))
    assert r["nc"] == 0.0 and math.isfinite(r["coll"])
    assert r["ttc"] == 0.0 and r["ttc_idx"] < r["coll"]


def test_rear_end_hit_is_not_at_fault(road, along):
    # a faster vehicle from behind runs into the ego: the track centre is behind the rear axle (> 150 deg)
    scene = road(agents=[{"x": -12.0, "vx": 10.0}])
    r = _run(scene, along(5.0 * T))
    assert r["nc"] == 1.0 and math.isinf(r["coll"])


def test_stopped_ego_is_not_at_fault(road, along):
    scene = road(agents=[{"x": 15.0, "vx": -5.0}], speed_mps=0.0)
    r = _run(scene, along(torch.zeros(41), speed_mps=0.0))
    assert r["nc"] == 1.0
    assert r["ttc"] == 1.0  # steps under 0.005 m/s are skipped


def test_static_object_gives_half(road, along):
    r = _run(road(agents=[{"cls": "TRAFFIC_CONE", "x": 12.0, "length": 0.5, "width": 0.5}]), along(5.0 * T))
    assert r["nc"] == 0.5


def test_object_overlapping_at_start_v1_scored_v2_removed(road, along):
    scene = road(agents=[{"cls": "BARRIER", "x": 4.0, "length": 1.0, "width": 1.0}])
    states = along(5.0 * T)
    assert _run(scene, states, "v1")["nc"] == 0.5
    assert _run(scene, states, "v2")["nc"] == 1.0  # log replay drops tracks overlapping the initial ego box


def test_lateral_hit_at_fault_only_in_multiple_lanes(road, along):
    # a vehicle in the left lane drifts... instead the ego drifts left into a parallel vehicle
    scene = road(agents=[{"x": 1.5, "y": 3.5, "vx": 5.0}])
    y = torch.clamp(T - 1.0, min=0.0) * 1.0  # moves left from t = 1 s at 1 m/s
    r = _run(scene, along(5.0 * T, y))
    assert r["areas"][0, :, M.EgoAreaIndex.MULTIPLE_LANES].any()
    assert r["nc"] == 0.0


def test_ttc_v1_sees_further_than_v2(road, along):
    # a stopped car far ahead: reached by the 0.9 s projection only after step 31
    scene = road(agents=[{"x": 32.5}])
    states = along(6.0 * T)
    ctx_v1 = _run(scene, states, "v1")
    ctx_v2 = _run(scene, states, "v2")
    assert ctx_v1["ttc"] == 0.0 and ctx_v1["ttc_idx"] > 31
    assert ctx_v2["ttc"] == 1.0


def test_red_light_crossed(road, along):
    states = along(12.0 * T)  # passes x = 30..40 before 4 s
    assert _run(road(red_light=True), states, "v2")["tlc"] == 0.0
    assert _run(road(red_light=False), states, "v2")["tlc"] == 1.0
    assert _run(road(red_light=True), along(5.0 * T), "v2")["tlc"] == 1.0  # stops short of it


def test_offroad_fails_dac(road, along):
    r = _run(road(), along(5.0 * T, -T))  # drifts right off the road
    assert r["dac"] == 0.0


def test_car_park_is_drivable_and_a_lane_alone_is_not(road, along):
    """DAC counts roadblocks, intersections and car parks; lanes and lane connectors are not drivable area."""
    from explorevla_rl import schema

    def rect(x0, x1):
        return torch.tensor([[x0, -1.75], [x1, -1.75], [x1, 5.25], [x0, 5.25]], dtype=F64)

    scene = road()
    scene.polygon_xy[0] = rect(-60.0, 10.0)  # the roadblock now ends at x = 10 ...
    scene.polygon_xy[2] = rect(10.0, 160.0)  # ... and polygon 2 covers the rest of the road
    states = along(5.0 * T)  # 0 -> 20 m: the corners pass from the roadblock into polygon 2
    scene.polygon_layer[2] = int(schema.MapLayer.CARPARK_AREA)
    assert _run(scene, states)["dac"] == 1.0
    scene.polygon_layer[2] = int(schema.MapLayer.LANE)
    assert _run(scene, states)["dac"] == 0.0
    scene.polygon_layer[2] = int(schema.MapLayer.INTERSECTION)
    assert _run(scene, states)["dac"] == 1.0


@pytest.mark.parametrize(("run", "expected"), [(20, 0.0), (19, 1.0)])
def test_lane_keeping_twenty_steps(run, expected):
    far = torch.zeros(1, 41, dtype=torch.bool)
    far[0, 5 : 5 + run] = True
    assert M.lane_keeping(far, torch.zeros_like(far)).item() == expected


def test_lane_keeping_intersection_steps_skip_without_reset():
    far = torch.zeros(1, 41, dtype=torch.bool)
    far[0, 0:25] = True
    inter = torch.zeros_like(far)
    inter[0, 10:16] = True  # 6 skipped steps in the middle: 19 counted far steps
    assert M.lane_keeping(far, inter).item() == 1.0
    far[0, 25] = True  # one more: 20
    assert M.lane_keeping(far, inter).item() == 0.0


def test_lane_keeping_from_geometry(road, along):
    y = torch.where(torch.arange(41) >= 10, 0.6, 0.0).to(F64)  # 0.6 m off the centerline from step 10
    assert _run(road(), along(5.0 * T, y))["lk"] == 0.0
    y = torch.where((torch.arange(41) >= 10) & (torch.arange(41) < 29), 0.6, 0.0).to(F64)  # 19 steps
    assert _run(road(), along(5.0 * T, y))["lk"] == 1.0


def test_driving_direction_windows():
    step = torch.full((1, 41), 0.25, dtype=F64)
    counted = torch.zeros(1, 41, dtype=torch.bool)
    counted[0, 1:8] = True  # 7 x 0.25 = 1.75 m < 2
    assert M.driving_direction(step, counted).item() == 1.0
    counted[0, 1:12] = True  # 11 samples = 2.75 m
    assert M.driving_direction(step, counted).item() == 0.5
    counted[0, 1:13] = True  # 12 samples, but the window holds 11
    assert M.driving_direction(step, counted).item() == 0.5
    assert M.driving_direction(step * 3, counted).item() == 0.0


def test_ddc_v2_skips_intersections(road, along):
    states = along(8.0 * T, 3.5)  # the whole way in the lane that is not on the route
    assert _run(road(), states, "v2")["ddc_v2"] == 0.0
    r = _run(road(intersection=(-10.0, 40.0)), states, "v2")
    assert r["center_inter"].all()
    assert r["ddc_v1"] == 0.0 and r["ddc_v2"] == 1.0


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_progress_under_five_metres_gives_one(version):
    ep = M.ego_progress(torch.tensor([3.0]), torch.tensor([1.0]), torch.tensor([4.0]), version=version)
    assert ep.item() == 1.0
    ep0 = M.ego_progress(torch.tensor([3.0]), torch.tensor([0.0]), torch.tensor([4.0]), version=version)
    assert ep0.item() == (0.0 if version == "v1" else 1.0)


def test_progress_normalisation_v1_masked_v2_raw():
    raw, mult, ref = torch.tensor([20.0]), torch.tensor([0.5]), torch.tensor([16.0])
    assert M.ego_progress(raw, mult, ref, version="v1").item() == pytest.approx(10.0 / 16.0)
    assert M.ego_progress(raw, mult, ref, version="v2").item() == 1.0  # clip(20 / 16)
    assert M.ego_progress(torch.tensor([8.0]), torch.tensor([1.0]), ref, version="v2").item() == 0.5


@pytest.mark.parametrize("road_heading", [math.pi - 1e-3, -math.pi + 1e-3])
def test_heading_wrapping_past_pi(road, along, road_heading):
    """Driving west: headings on both sides of +-pi must give the same areas, progress and scores."""
    scene = road(heading=road_heading)
    states = along(5.0 * T, 0.0, road_heading=road_heading)
    states[0, ::2, 2] = road_heading  # alternate the representation of the same direction
    states[0, 1::2, 2] = road_heading - math.copysign(2 * math.pi, road_heading)
    r = _run(scene, states, "v2")
    assert (r["dac"], r["lk"], r["ddc_v2"], r["nc"]) == (1.0, 1.0, 1.0, 1.0)
    assert r["progress"] == pytest.approx(20.0, abs=1e-6)


def test_human_filter_only_on_zero():
    agent = torch.tensor([0.0, 0.5, 0.0, 1.0])
    human = torch.tensor([0.0, 0.5, 1.0, 0.0])
    assert M.human_filter(agent, human).tolist() == [1.0, 0.5, 0.0, 1.0]


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_pruned_contacts_equal_the_dense_box_test(public_cases, version):
    """The (row, agent) and distance pruning of `collisions._contacts` never drops a touching pair."""
    from explorevla_rl.scenes.parity_cases import case_to_scene
    from explorevla_rl.scoring import geometry as G

    scenes = stack_scenes([case_to_scene(c) for c in public_cases[:6]])
    ctx = M.build_context(scenes, version=version)
    o = ctx.agent_obb
    g = torch.Generator().manual_seed(4)
    n, frames = 12, torch.arange(0, 20, 2)
    sid = torch.arange(n) % len(public_cases[:6])
    A = o.cx.shape[1]
    # ego boxes around agents' positions: many touch, some barely miss
    pick = torch.randint(0, A, (n, len(frames)), generator=g)
    base_x = o.cx[sid[:, None], pick, frames[None]]
    base_y = o.cy[sid[:, None], pick, frames[None]]
    finite = torch.isfinite(base_x) & torch.isfinite(base_y)
    jitter = (torch.rand(2, n, len(frames), generator=g, dtype=F64) - 0.5) * 12.0
    heading = torch.rand(n, len(frames), generator=g, dtype=F64) * 6.3
    ego = G.OBB(
        torch.where(finite, base_x, 0.0) + jitter[0],
        torch.where(finite, base_y, 0.0) + jitter[1],
        torch.cos(heading),
        torch.sin(heading),
        G.EGO_HALF_LENGTH_M,
        G.EGO_HALF_WIDTH_M,
    )
    got = collisions._contacts(ego, sid, frames, ctx)  # [n, M, A]

    def at(x):  # [B, A, F] -> [n, M, A]
        return x[:, :, frames].transpose(1, 2)[sid]

    agents = G.OBB(at(o.cx), at(o.cy), at(o.cos), at(o.sin), at(o.half_length), at(o.half_width))
    e = G.OBB(
        ego.cx[..., None],
        ego.cy[..., None],
        ego.cos[..., None],
        ego.sin[..., None],
        ego.half_length,
        ego.half_width,
    )
    want = G.obb_intersects(e, agents) & at(ctx.agent_present)
    assert int(want.sum()) > 5  # the test exercises real contacts
    assert torch.equal(got, want)

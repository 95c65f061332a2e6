import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from explorevla_rl.scenes.synthetic.roads import ROAD_TYPES, build_road
from explorevla_rl.schema import MapLayer

CASES = [(s, t) for t in ROAD_TYPES for s in range(6)]


def _polys(road, layer):
    return [Polygon(p.ring) for p in road.polygons if p.layer == layer]


@pytest.mark.parametrize(("seed", "road_type"), CASES)
def test_polygons_are_valid_and_lanes_tile_their_roadblocks(seed, road_type):
    road = build_road(road_type, np.random.default_rng(seed))
    assert all(Polygon(p.ring).is_valid for p in road.polygons)
    blocks = _polys(road, MapLayer.ROADBLOCK)
    lanes = _polys(road, MapLayer.LANE)
    for block in blocks:
        mine = [lane for lane in lanes if block.buffer(1e-6).contains(lane)]
        assert mine, "every roadblock holds lanes"
        union = shapely.union_all(mine)
        # exact tiling: the lanes cover the roadblock and do not overlap each other
        assert union.symmetric_difference(block).area < 1e-6 * block.area
        assert sum(lane.area for lane in mine) == pytest.approx(block.area, rel=1e-9)
    # every lane sits in exactly one roadblock
    for lane in lanes:
        assert sum(block.buffer(1e-6).contains(lane) for block in blocks) == 1


@pytest.mark.parametrize("seed", range(6))
def test_lane_connectors_lie_inside_the_intersection(seed):
    road = build_road("intersection", np.random.default_rng(seed))
    (box,) = _polys(road, MapLayer.INTERSECTION)
    connectors = _polys(road, MapLayer.LANE_CONNECTOR)
    assert len(connectors) == len(road.lights) >= 8
    for c in connectors:
        assert box.buffer(1e-6).contains(c)
    # traffic lights point at lane-connector polygons
    assert all(road.polygons[i].layer == MapLayer.LANE_CONNECTOR for i, _ in road.lights)


@pytest.mark.parametrize(("seed", "road_type"), CASES)
def test_route_runs_through_on_route_lanes(seed, road_type):
    road = build_road(road_type, np.random.default_rng(seed))
    on_route = shapely.union_all([Polygon(p.ring) for p in road.polygons if p.on_route])
    s = np.arange(road.ego_s_m - 20.0, road.ego_s_m + 100.0, 1.0)
    xy, _ = road.route.interp(s)
    assert shapely.contains_xy(on_route, xy[:, 0], xy[:, 1]).all()
    lanes = (MapLayer.LANE, MapLayer.LANE_CONNECTOR)
    assert not any(p.on_route for p in road.polygons if p.layer not in lanes)


def test_unknown_road_type_is_refused_by_name():
    with pytest.raises(ValueError, match="unknown road_type 'roundabout'"):
        build_road("roundabout", np.random.default_rng(0))

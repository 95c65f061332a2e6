"""Route correction, starting lane, centerline and the scene excerpt on the verified toy map (and on small
graphs for the searches), against the expected results of the map spec and hand-computed values."""

import itertools
import random

import numpy as np
import pytest
import shapely

from explorevla_rl import schema
from explorevla_rl.convert import nuplan_route
from explorevla_rl.convert.nuplan_map import NuPlanLayer, NuPlanMap, write_toy_maps_root
from explorevla_rl.convert.nuplan_route import (
    bfs_blocks,
    correct_route,
    dijkstra_lanes,
    remove_route_loops,
    roadblock_candidates,
    starting_lane,
)
from tests.convert.fixtures_map import (
    OX,
    OY,
    FakeEdge,
    FakeGraph,
    at,
    grid_city_layers,
    literal_bfs,
    toy_layers,
    toy_map,
    write_layers,
)

L = schema.MapLayer


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("maps")
    write_toy_maps_root(root)
    return NuPlanMap.open(root, "us-nv-las-vegas-strip")


@pytest.fixture(scope="module")
def toy2(tmp_path_factory):
    """The toy map with lane 1001 (index 1, y -6..-2) in roadblock 100."""
    return toy_map(tmp_path_factory.mktemp("maps2"), second_lane=True)


# --------------------------------------------------------------------------------------------------
# the expected results of the spec's toy map


def test_scene_map_of_the_spec(toy):
    sm = toy.scene_map(ego_pose=at(10.0), route_roadblock_ids=["100", "300", "200"])
    assert sm.route_roadblock_ids == ["100", "300", "200"]  # unchanged
    assert sm.route_lane_ids == ["1000", "3000", "2000"]
    assert sm.starting_lane_id == "1000"
    assert sm.speed_limit_mps == 13.4
    assert sm.polygon_tokens == ["100", "200", "1000", "2000", "3000", "400"]
    assert sm.polygon_layer == [L.ROADBLOCK, L.ROADBLOCK, L.LANE, L.LANE, L.LANE_CONNECTOR, L.INTERSECTION]
    assert sm.polygon_on_route == [False, False, True, True, True, False]
    assert sm.lane_connector_polygon_index == {"3000": 4}
    # centerline: 7 vertices x = 0, 25, 50, 50, 60, 60, 110 at y = 0, heading 0, 110 m long
    assert sm.centerline.shape == (7, 3) and sm.centerline.dtype == np.float64
    np.testing.assert_allclose(sm.centerline[:, 0] - OX, [0, 25, 50, 50, 60, 60, 110], atol=1e-6)
    np.testing.assert_allclose(sm.centerline[:, 1] - OY, 0.0, atol=1e-6)
    np.testing.assert_allclose(sm.centerline[:, 2], 0.0, atol=1e-9)
    steps = np.hypot(*np.diff(sm.centerline[:, :2], axis=0).T)
    assert steps.sum() == pytest.approx(110.0, abs=1e-6)
    # polygons: open rings in global coordinates, a 4-vertex box for the lane
    ring = sm.polygon_xy[2]
    assert ring.shape == (4, 2) and ring.dtype == np.float64
    np.testing.assert_allclose(sorted(set(np.round(ring[:, 0] - OX, 6))), [0.0, 50.0])
    assert shapely.Polygon(sm.polygon_xy[5]).area == pytest.approx(12 * 6 - (4 - np.pi), rel=1e-3)


def test_route_fix_1_backward_search_prepends_the_blocks_behind(toy):
    assert correct_route(toy, ego_pose=at(10.0), route_roadblock_ids=["200"]) == ["100", "300", "200"]
    sm = toy.scene_map(ego_pose=at(10.0), route_roadblock_ids=["200"])
    assert sm.starting_lane_id == "1000" and len(sm.centerline) == 7
    assert sm.route_lane_ids == ["1000", "3000", "2000"] and sm.logged_route_lane_ids == ["2000"]
    assert sm.polygon_on_route == [False, False, True, True, True, False]


def test_route_fix_2_fills_the_gap(toy):
    assert correct_route(toy, ego_pose=at(10.0), route_roadblock_ids=["100", "200"]) == ["100", "300", "200"]


def test_route_repeats_and_unknown_ids(toy):
    assert correct_route(toy, ego_pose=at(10.0), route_roadblock_ids=["100", "100", "300", "200"]) == [
        "100", "300", "200"]
    with pytest.warns(UserWarning, match=r"route roadblock ids \['999'\] are not in .*map.gpkg"):
        route = correct_route(toy, ego_pose=at(10.0), route_roadblock_ids=["100", "999", "300", "200"])
    assert route == ["100", "300", "200"]
    with pytest.raises(ValueError, match=r"none of the route roadblock ids \['7', '8'\] exists in .*gpkg"):
        correct_route(toy, ego_pose=at(10.0), route_roadblock_ids=["7", "8"])
    with pytest.raises(ValueError, match="the route is empty"):
        correct_route(toy, ego_pose=at(10.0), route_roadblock_ids=[])


def test_starting_on_the_exit_lane_has_no_speed_limit(toy):
    sm = toy.scene_map(ego_pose=at(80.0), route_roadblock_ids=["200"])
    assert sm.route_roadblock_ids == ["200"] and sm.starting_lane_id == "2000"
    assert sm.speed_limit_mps is None  # lane 2000's speed_limit_mps is NULL
    np.testing.assert_allclose(sm.centerline[:, 0] - OX, [60, 110], atol=1e-6)


def test_scene_map_checks_the_pose(toy):
    with pytest.raises(ValueError, match=r"ego_pose must be \[x, y, heading\] .*got shape \(2,\)"):
        toy.scene_map(ego_pose=[1.0, 2.0], route_roadblock_ids=["100"])
    with pytest.raises(ValueError, match="3 finite float64"):
        toy.scene_map(ego_pose=[np.nan, 2.0, 0.0], route_roadblock_ids=["100"])


def test_radius_limits_the_excerpt(toy):
    sm = toy.scene_map(ego_pose=at(10.0), route_roadblock_ids=["100"], radius_m=20.0)
    # the box around the ego centre (x = 11.461) reaches x = 31.461: roadblock 100 only
    assert sm.polygon_tokens == ["100", "1000"]
    assert sm.route_roadblock_ids == ["100"] and len(sm.centerline) == 3


# --------------------------------------------------------------------------------------------------
# start-block candidates and starting lane


def test_candidates_within_3m_and_45deg(toy):
    # the spec's case: the nearest baseline vertex is 10 m away, the fallback still picks roadblock 100
    assert roadblock_candidates(toy, at(10.0), ["100", "300", "200"]) == ("100", ["100"])
    # nearest vertex (25, 0) is 1.12 m away, heading error 0: on-route candidate
    assert roadblock_candidates(toy, at(24.0, 0.5), ["100"]) == ("100", ["100"])
    # the same block off the route
    assert roadblock_candidates(toy, at(24.0, 0.5), ["200"]) == ("100", ["100"])
    # driving against the lane: heading error pi fails the test; the fallback keeps the closest block
    assert roadblock_candidates(toy, at(24.0, 0.5, np.pi), ["100"]) == ("100", ["100"])


def test_candidates_far_from_the_map_take_the_nearest_of_each_layer(toy):
    # nothing within 1 m: nearest roadblock (100) and connector (300); 100's nearest vertex is closer
    assert roadblock_candidates(toy, at(-500.0), ["200"]) == ("100", ["100", "300"])
    assert roadblock_candidates(toy, at(55.0, 500.0), ["200"])[1] == ["100", "300"]
    assert roadblock_candidates(toy, at(55.0, 500.0), ["200"])[0] == "300"  # (50, 0) beats (25, 0)


def test_starting_lane_by_heading_then_containment_then_distance(toy2):
    route = ["100", "300", "200"]
    lanes = nuplan_route.route_lane_ids(toy2, route)
    assert lanes == ["1000", "1001", "3000", "2000"]
    drivable = nuplan_route.drivable_map(toy2, center_xy=at(10.0)[:2], radius_m=100.0)
    assert drivable.tokens == ["100", "200", "1000", "1001", "2000", "3000", "400"]
    assert starting_lane(toy2, drivable=drivable, ego_pose=at(10.0, -4.0), route_lane_ids=lanes) == "1001"
    assert starting_lane(toy2, drivable=drivable, ego_pose=at(10.0, 1.0), route_lane_ids=lanes) == "1000"
    # rear axle off every lane, box centre inside lane 1001 (x 0 .. 50): containment
    assert starting_lane(toy2, drivable=drivable, ego_pose=at(-1.0, -4.0), route_lane_ids=lanes) == "1001"
    # far below the map: the lane nearest the ego box
    assert starting_lane(toy2, drivable=drivable, ego_pose=at(10.0, -20.0), route_lane_ids=lanes) == "1001"
    assert starting_lane(toy2, drivable=drivable, ego_pose=at(10.0, 20.0), route_lane_ids=lanes) == "1000"
    assert starting_lane(toy2, drivable=drivable, ego_pose=at(10.0), route_lane_ids=[]) is None


def test_ego_footprint_polygon():
    box = nuplan_route.ego_footprint_polygon(np.array([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(box.bounds, (-1.127, -1.1485, 4.049, 1.1485), atol=1e-9)
    turned = nuplan_route.ego_footprint_polygon(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(turned.bounds, (-1.1485, -1.127, 1.1485, 4.049), atol=1e-9)


# --------------------------------------------------------------------------------------------------
# the searches on small graphs


def test_bfs_matches_the_literal_search_on_random_graphs():
    rng = random.Random(0)
    checked = found = 0
    for _ in range(300):
        n = rng.randint(2, 8)
        ids = [str(i) for i in range(n)]
        successors = {b: [rng.choice(ids) for _ in range(rng.randint(0, 3))] for b in ids}
        graph = FakeGraph(successors)
        start = rng.choice(ids)
        targets = rng.sample(ids, rng.randint(1, 2))
        depth = rng.randint(1, 7)
        for forward in (True, False):
            expected = literal_bfs(graph, start, targets, depth, forward)
            assert bfs_blocks(graph, start, targets, max_depth=depth, forward=forward) == expected, (
                successors, start, targets, depth, forward)
            checked += 1
            found += expected is not None
    assert found > 100 and checked - found > 100  # both outcomes exercised


def test_bfs_parent_is_the_last_queued():
    # a -> b, a -> c, b -> d, c -> d: d is queued by b then by c; NAVSIM's parent of d is c
    graph = FakeGraph({"a": ["b", "c"], "b": ["d"], "c": ["d"], "d": []})
    assert bfs_blocks(graph, "a", ["d"], max_depth=5) == ["a", "c", "d"]
    assert bfs_blocks(graph, "d", ["a"], max_depth=5, forward=False) == ["a", "c", "d"]
    assert bfs_blocks(graph, "a", ["a"], max_depth=1) == ["a"]  # the start is a goal too
    assert bfs_blocks(graph, "a", ["d"], max_depth=2) is None  # d is at depth 3


def test_bfs_stays_linear_where_the_literal_search_explodes():
    # a ladder of 40 rungs with two parallel edges per rung: 2^40 paths, 41 blocks
    successors = {str(i): [str(i + 1), str(i + 1)] for i in range(40)}
    successors["40"] = []
    path = bfs_blocks(FakeGraph(successors), "0", ["40"], max_depth=45)
    assert path == [str(i) for i in range(41)]


def _lane_graph():
    # e1 (block A) -> e2 (B, 10 m) -> e4 (C, 10 m); e1 -> e3 (B, 2 m) -> e4; e4 -> e5 (D, 1 m)
    edges = {
        "e1": FakeEdge("e1", "A", ("e2", "e3"), 5.0),
        "e2": FakeEdge("e2", "B", ("e4",), 10.0),
        "e3": FakeEdge("e3", "B", ("e4",), 2.0),
        "e4": FakeEdge("e4", "C", ("e5",), 10.0),
        "e5": FakeEdge("e5", "D", (), 1.0),
    }
    return FakeGraph({}, edges=edges)


def test_dijkstra_shortest_path_and_fallback():
    graph = _lane_graph()
    allowed = ["e1", "e2", "e3", "e4", "e5"]
    assert dijkstra_lanes(graph, start_id="e1", target_block_id="C", allowed_ids=allowed) == (
        ["e1", "e3", "e4"], True)
    assert dijkstra_lanes(graph, start_id="e1", target_block_id="A", allowed_ids=allowed) == (["e1"], True)
    # e3 not allowed: through e2
    assert dijkstra_lanes(graph, start_id="e1", target_block_id="C", allowed_ids=["e2", "e4"]) == (
        ["e1", "e2", "e4"], True)
    # target unreachable: the cheapest of the deepest expanded edges (e5 at depth 4)
    assert dijkstra_lanes(graph, start_id="e1", target_block_id="Z", allowed_ids=allowed) == (
        ["e1", "e3", "e4", "e5"], False)
    # e4 not allowed: deepest are e2 (cost 11) and e3 (cost 3), e3 wins
    assert dijkstra_lanes(graph, start_id="e1", target_block_id="Z", allowed_ids=["e2", "e3"]) == (
        ["e1", "e3"], False)


def test_remove_route_loops_cuts_at_the_first_overlapping_connector():
    box = shapely.box
    polygons = {"c1": box(0, 0, 10, 10), "c2": box(20, 0, 30, 10), "c3": box(9, 0, 12, 10),  # 10 m^2 on c1
                "c4": box(9.95, 0, 12, 10)}  # 0.5 m^2 on c1
    graph = FakeGraph({k: [] for k in ["r1", "c1", "r2", "c2", "c3", "c4"]}, polygons=polygons,
                      connectors={"c1", "c2", "c3", "c4"})
    assert remove_route_loops(graph, ["r1", "c1", "r2", "c2", "c3", "r1"]) == ["r1", "c1", "r2", "c2"]
    assert remove_route_loops(graph, ["r1", "c1", "r2", "c4", "c2"]) == ["r1", "c1", "r2", "c4", "c2"]
    assert remove_route_loops(graph, ["c1", "r1"]) == ["c1", "r1"]


def test_multipolygon_parts_become_rings_with_one_token(tmp_path):
    two = shapely.MultiPolygon([shapely.box(49, -3, 55, 3), shapely.box(55, -3, 61, 3)])
    layers = toy_layers(intersections=("MultiPolygon", ("fid",), [(two, 400)]))
    path = write_layers(tmp_path / "m.gpkg", layers)
    sm = NuPlanMap(gpkg_path=path, map_name="x").scene_map(ego_pose=at(10.0), route_roadblock_ids=["100"])
    assert sm.polygon_tokens == ["100", "200", "1000", "2000", "3000", "400", "400"]
    assert sm.polygon_layer[-2:] == [L.INTERSECTION, L.INTERSECTION]
    assert [len(r) for r in sm.polygon_xy[-2:]] == [4, 4]
    np.testing.assert_allclose(np.sort(np.unique(sm.polygon_xy[-1][:, 0])) - OX, [55, 61], atol=1e-6)


# --------------------------------------------------------------------------------------------------
# a 3 x 3 grid city: turns, two lanes per road, connectors left out of the logged route


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    path = write_layers(tmp_path_factory.mktemp("city") / "map.gpkg", grid_city_layers(3))
    return NuPlanMap(gpkg_path=path, map_name="x")


def _roadblock_at(m, x, y):
    (block,) = m.containing_ids(at(x, y)[:2], NuPlanLayer.ROADBLOCK)
    return block


def test_city_route_through_a_left_turn(city):
    east_1, east_2 = _roadblock_at(city, 50, -2), _roadblock_at(city, 150, -2)
    north = _roadblock_at(city, 202, 50)  # (200, 0) -> (200, 100): lanes at x 200..208
    sm = city.scene_map(ego_pose=at(20.0, -2.0), route_roadblock_ids=[east_1, east_2, north])
    route = sm.route_roadblock_ids
    assert len(route) == 5 and route[0::2] == [east_1, east_2, north]
    for a, b in itertools.pairwise(route):
        assert a in city.block(b).incoming_ids  # every gap filled by its connector
    start = city.edge(sm.starting_lane_id)
    assert start.roadblock_id == east_1 and start.lane_index == 0  # the left lane, y -4..0
    # 3 lanes of 5 vertices, a straight connector (2) and the L-shaped left turn (3)
    c = sm.centerline - np.array([OX, OY, 0.0])
    assert c.shape == (20, 3)
    np.testing.assert_allclose(c[0], [10.0, -2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(c[-1], [202.0, 90.0, np.pi / 2], atol=1e-9)
    # the junction vertex twice (end of lane 2, start of the turn), the turn's corner, its end
    turn = [[190, -2, 0], [190, -2, 0], [202, -2, np.pi / 2], [202, 10, np.pi / 2]]
    np.testing.assert_allclose(c[11:15], turn, atol=1e-9)
    steps = np.hypot(*np.diff(c[:, :2], axis=0).T)
    assert steps.max() <= 20.0 + 1e-9 and steps.sum() == pytest.approx(180 + 12 + 12 + 80)


def test_city_starting_lane_follows_the_pose(city):
    east_1 = _roadblock_at(city, 50, -2)
    for y, index in ((-2.0, 0), (-6.0, 1)):
        sm = city.scene_map(ego_pose=at(30.0, y), route_roadblock_ids=[east_1])
        assert city.edge(sm.starting_lane_id).lane_index == index
        np.testing.assert_allclose(sm.centerline[:, 1] - OY, y, atol=1e-9)


def test_city_searches_match_the_literal_search(city):
    rng = random.Random(1)
    ids = [str(int(f)) for name in ("lane_groups_polygons", "lane_group_connectors")
           for f in city.table(name).fids]
    for _ in range(150):
        start, target = rng.choice(ids), rng.choice(ids)
        depth = rng.randint(1, 9)
        for forward in (True, False):
            assert bfs_blocks(city, start, [target], max_depth=depth, forward=forward) == literal_bfs(
                city, start, [target], depth, forward)

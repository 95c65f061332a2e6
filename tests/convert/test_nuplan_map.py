"""The nuPlan GeoPackage reader on the verified toy map: files, CRS, map objects, queries, errors."""

import json

import numpy as np
import pyogrio
import pytest
import shapely

from explorevla_rl.convert.nuplan_map import (
    MapFormatError,
    NuPlanLayer,
    NuPlanMap,
    find_map_file,
    resolve_map_name,
    write_toy_gpkg,
    write_toy_maps_root,
)
from tests.convert.fixtures_map import OX, OY, at, toy_layers, toy_map, write_layers


def assert_bounds(geometry, expected_rel):
    """Bounds of ``geometry`` equal ``expected_rel`` (relative to the toy origin) to 1e-6 m."""
    expected = np.array(expected_rel, dtype=np.float64) + np.array([OX, OY, OX, OY])
    np.testing.assert_allclose(geometry.bounds, expected, atol=1e-6, rtol=0)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """The toy map as the real files store it (EPSG:4326), shared by the read-only tests."""
    return toy_map(tmp_path_factory.mktemp("toy"))


@pytest.fixture(scope="module")
def toy_utm(tmp_path_factory):
    """The toy map stored in EPSG:32611 (exact coordinates)."""
    return toy_map(tmp_path_factory.mktemp("toy_utm"), wgs84=False)

# --------------------------------------------------------------------------------------------------
# files and CRS


def test_open_finds_the_version_from_the_index_and_caches(tmp_path):
    gpkg = write_toy_maps_root(tmp_path, version="9.15.1915")
    assert find_map_file(tmp_path, "us-nv-las-vegas-strip") == gpkg
    assert gpkg == tmp_path / "us-nv-las-vegas-strip" / "9.15.1915" / "map.gpkg"
    a = NuPlanMap.open(tmp_path, "us-nv-las-vegas-strip")
    assert NuPlanMap.open(tmp_path, "las_vegas") is a  # OpenScene's alias, same file, same object
    assert NuPlanMap.open(tmp_path, "us-nv-las-vegas-strip.gpkg") is a
    assert a.map_name == "us-nv-las-vegas-strip"


def test_open_without_index_globs_the_single_version(tmp_path):
    gpkg = write_toy_gpkg(tmp_path / "sg-one-north" / "9.17.1964" / "map.gpkg")
    assert find_map_file(tmp_path, "sg-one-north") == gpkg
    write_toy_gpkg(tmp_path / "sg-one-north" / "9.99" / "map.gpkg")
    with pytest.raises(MapFormatError, match=r"2 files sg-one-north/\*/map.gpkg \(expected exactly one\)"):
        find_map_file(tmp_path, "sg-one-north")


def test_resolve_map_name():
    assert resolve_map_name("las_vegas") == "us-nv-las-vegas-strip"
    assert resolve_map_name("us-ma-boston.gpkg") == "us-ma-boston"


def test_missing_root_index_entry_and_file_are_named(tmp_path):
    with pytest.raises(MapFormatError, match=r"maps root .*nowhere' is not a folder; pass the nuPlan maps"):
        NuPlanMap.open(tmp_path / "nowhere", "us-nv-las-vegas-strip")
    write_toy_maps_root(tmp_path)
    with pytest.raises(MapFormatError, match=r"nuplan-maps-v1.0.json has no \{'version': ...\} entry for "
                                             r"map 'us-ma-boston' \(it lists \['us-nv-las-vegas-strip'\]\)"):
        NuPlanMap.open(tmp_path, "us-ma-boston")
    (tmp_path / "nuplan-maps-v1.0.json").write_text(json.dumps({"us-ma-boston": {"version": "1.2"}}))
    with pytest.raises(MapFormatError, match=r"says map 'us-ma-boston' is version '1.2', but "
                                             r".*us-ma-boston/1.2/map.gpkg does not exist"):
        NuPlanMap.open(tmp_path, "us-ma-boston")
    (tmp_path / "nuplan-maps-v1.0.json").write_text("{not json")
    with pytest.raises(MapFormatError, match=r"nuplan-maps-v1.0.json: not valid JSON"):
        NuPlanMap.open(tmp_path, "us-ma-boston")
    with pytest.raises(MapFormatError, match=r"map file .*missing.gpkg' does not exist"):
        NuPlanMap(gpkg_path=tmp_path / "missing.gpkg", map_name="x")


def test_layers_are_stored_in_wgs84_and_read_in_utm(toy):
    m = toy
    info = pyogrio.read_info(m.path, layer="lanes_polygons")
    assert info["crs"] == "EPSG:4326"
    lon, lat = info["total_bounds"][:2]
    assert -115.3 < lon < -115.0 and 36.0 < lat < 36.3  # Las Vegas (UTM zone 11: -120..-114 deg)
    assert m.crs == "EPSG:32611"
    assert_bounds(m.edge("1000").polygon, (0, -2, 50, 2))
    assert_bounds(m.block("200").polygon, (60, -2, 110, 2))


def test_wgs84_and_utm_storage_read_the_same(toy, toy_utm):
    a, b = toy, toy_utm
    assert pyogrio.read_info(b.path, layer="lanes_polygons")["crs"] == "EPSG:32611"
    for edge in ("1000", "2000", "3000"):
        np.testing.assert_allclose(a.edge(edge).discrete_path, b.edge(edge).discrete_path, atol=1e-6, rtol=0)
        assert a.edge(edge).polygon.hausdorff_distance(b.edge(edge).polygon) < 1e-6


# --------------------------------------------------------------------------------------------------
# map objects


def test_lane_graph_links_and_attributes(toy):
    m = toy
    lane, connector, exit_lane = m.edge("1000"), m.edge("3000"), m.edge("2000")
    assert (lane.layer, connector.layer) == (NuPlanLayer.LANE, NuPlanLayer.LANE_CONNECTOR)
    assert lane.outgoing_ids == ("3000",) and connector.outgoing_ids == ("2000",)
    assert exit_lane.incoming_ids == ("3000",) and connector.incoming_ids == ("1000",)
    assert lane.incoming_ids == () and exit_lane.outgoing_ids == ()
    assert (lane.roadblock_id, connector.roadblock_id, exit_lane.roadblock_id) == ("100", "300", "200")
    assert (lane.speed_limit_mps, exit_lane.speed_limit_mps, connector.speed_limit_mps) == (13.4, None, 8.0)
    assert (lane.lane_index, lane.left_boundary_id, lane.right_boundary_id) == (0, "1", "2")
    assert (connector.left_boundary_id, connector.right_boundary_id) == ("5", "6")
    assert m.edge("42") is None and m.edge("100") is None


def test_blocks(toy):
    m = toy
    rb, rbc = m.block("100"), m.block("300")
    assert (rb.layer, rb.edge_ids, rb.incoming_ids, rb.outgoing_ids) == (
        NuPlanLayer.ROADBLOCK, ("1000",), (), ("300",))
    assert m.block("200").incoming_ids == ("300",)
    assert (rbc.is_connector, rbc.edge_ids, rbc.incoming_ids, rbc.outgoing_ids, rbc.intersection_id) == (
        True, ("3000",), ("100",), ("200",), "400")
    assert m.block("1000") is None


def test_discrete_path_has_one_pose_per_vertex(toy_utm):
    m = toy_utm
    expected = [[OX, OY, 0.0], [OX + 25, OY, 0.0], [OX + 50, OY, 0.0]]
    np.testing.assert_allclose(m.edge("1000").discrete_path, expected, atol=1e-9, rtol=0)
    assert m.edge("1000").discrete_path.dtype == np.float64
    assert m.edge("1000").length_m == pytest.approx(50.0)


def test_traffic_light_connector_and_its_stop_line(toy):
    m = toy
    assert m.edge("3000").has_traffic_light and m.edge("3000").stop_line_ids == ("500",)
    assert not m.edge("1000").has_traffic_light
    assert m.stop_line_ids("3000") == ["500"]  # the stop polygon intersects the connector's baseline
    with pytest.raises(KeyError, match="'1000' is not a lane connector"):
        m.stop_line_ids("1000")


def test_stop_line_fallback_is_the_one_nearest_the_first_vertex(tmp_path):
    box = shapely.box
    stops = ("Polygon", ("fid", "stop_polygon_type_fid"),
             [(box(40, -2, 41, 2), 500, 2), (box(45, -2, 46, 2), 501, 2)])
    connectors = ("LineString", ("fid", "exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid",
                                 "speed_limit_mps", "traffic_light_stop_line_fids"),
                  [(shapely.LineString([(50, 0), (60, 0)]), 3000, 1000, 2000, 300, 8.0, " 500, 501,")])
    path = write_layers(tmp_path / "m.gpkg", toy_layers(stop_polygons=stops, lane_connectors=connectors))
    m = NuPlanMap(gpkg_path=path, map_name="x")
    assert m.edge("3000").stop_line_ids == ("500", "501")
    assert m.stop_line_ids("3000") == ["501"]  # neither intersects; 501 is 4 m from (50, 0), 500 is 9 m


def test_adjacent_lanes(tmp_path):
    m = toy_map(tmp_path, second_lane=True)
    assert m.block("100").edge_ids == ("1000", "1001")
    assert_bounds(m.edge("1001").polygon, (0, -6, 50, -2))
    assert_bounds(m.edge("2000").polygon, (60, -2, 110, 2))
    assert_bounds(m.block("100").polygon, (0, -6, 50, 2))
    assert m.adjacent_lane_ids("1000") == (None, "1001")
    assert m.adjacent_lane_ids("1001") == ("1000", None)
    assert m.adjacent_lane_ids("2000") == (None, None)
    with pytest.raises(KeyError, match="'3000' is not a lane"):
        m.adjacent_lane_ids("3000")


# --------------------------------------------------------------------------------------------------
# spatial queries


def test_proximal_objects_of_the_spec(toy):
    m = toy
    xy = at(10.0)[:2]
    found = {layer: m.proximal_ids(xy, 100.0, layer) for layer in NuPlanLayer}
    assert found[NuPlanLayer.ROADBLOCK] == ["100", "200"]
    assert found[NuPlanLayer.ROADBLOCK_CONNECTOR] == ["300"]
    assert found[NuPlanLayer.INTERSECTION] == ["400"]
    assert found[NuPlanLayer.CARPARK_AREA] == []
    assert m.proximal_ids(xy, 1.0, NuPlanLayer.ROADBLOCK) == ["100"]


def test_lane_connector_queries_use_line_for_boxes_and_polygon_for_points(toy):
    m = toy
    xy = at(55.0, 1.5)[:2]
    assert m.proximal_ids(xy, 0.4, NuPlanLayer.LANE_CONNECTOR) == []  # box y 1.1..1.9 misses the line y = 0
    assert m.containing_ids(xy, NuPlanLayer.LANE_CONNECTOR) == ["3000"]
    assert m.proximal_ids(xy, 1.6, NuPlanLayer.LANE_CONNECTOR) == ["3000"]


def test_containing_is_strict_interior(toy_utm):
    m = toy_utm  # exact coordinates: (50, 0) lies on the lane's edge
    assert m.containing_ids(at(49.0)[:2], NuPlanLayer.LANE) == ["1000"]
    assert m.containing_ids(at(50.0)[:2], NuPlanLayer.LANE) == []
    assert m.containing_ids(at(55.0)[:2], NuPlanLayer.INTERSECTION) == ["400"]
    assert m.containing_id(at(49.0)[:2], NuPlanLayer.LANE) == "1000"
    assert m.containing_id(at(50.0)[:2], NuPlanLayer.LANE) is None


def test_containing_id_refuses_several(tmp_path):
    blocks = ("Polygon", ("fid",), [(shapely.box(0, -2, 50, 2), 100), (shapely.box(20, -2, 110, 2), 200)])
    path = write_layers(tmp_path / "overlap.gpkg", toy_layers(lane_groups_polygons=blocks))
    m = NuPlanMap(gpkg_path=path, map_name="x")
    assert m.containing_id(at(10.0)[:2], NuPlanLayer.ROADBLOCK) == "100"
    with pytest.raises(ValueError, match=r"2 ROADBLOCK objects \['100', '200'\] contain the point"):
        m.containing_id(at(30.0)[:2], NuPlanLayer.ROADBLOCK)


def test_nearest(toy):
    m = toy
    block, distance = m.nearest_id(at(-10.0)[:2], NuPlanLayer.ROADBLOCK)
    assert block == "100" and distance == pytest.approx(10.0, abs=1e-6)
    block, distance = m.nearest_id(at(55.0, 12.0)[:2], NuPlanLayer.ROADBLOCK_CONNECTOR)
    assert block == "300" and distance == pytest.approx(10.0, abs=1e-6)
    assert m.nearest_id(at(0.0)[:2], NuPlanLayer.CARPARK_AREA) is None


# --------------------------------------------------------------------------------------------------
# bad files


def test_missing_meta_layer_column_and_bad_crs_are_named(tmp_path):
    path = write_layers(tmp_path / "nometa.gpkg", toy_layers(), projected=None)
    with pytest.raises(MapFormatError, match=r"nometa.gpkg: layer 'meta' is missing; .*projectedCoordSystem"):
        NuPlanMap(gpkg_path=path, map_name="x")
    path = write_layers(tmp_path / "crs.gpkg", toy_layers(), projected="utm11n")
    with pytest.raises(MapFormatError, match=r"crs.gpkg: meta 'projectedCoordSystem' is 'utm11n', expected "
                                             r"'epsg:<code>'"):
        NuPlanMap(gpkg_path=path, map_name="x")
    path = write_layers(tmp_path / "zone.gpkg", toy_layers(), projected="epsg:999999")
    with pytest.raises(MapFormatError, match=r"zone.gpkg: GDAL cannot reproject layer '\w+' "
                                             r"to EPSG:999999 .*check meta 'projectedCoordSystem'"):
        NuPlanMap(gpkg_path=path, map_name="x").block("100")
    path = write_layers(tmp_path / "nolayer.gpkg", toy_layers(lane_groups_polygons=None))
    m = NuPlanMap(gpkg_path=path, map_name="x")
    with pytest.raises(MapFormatError, match=r"nolayer.gpkg: layer 'lane_groups_polygons' is missing; a "
                                             r"nuPlan map.gpkg holds it with the columns \['fid'\]"):
        m.block("100")
    lanes = ("Polygon", ("fid", "lane_fid", "lane_group_fid", "lane_index"),
             [(shapely.box(0, -2, 50, 2), 1000, 1000, 100, 0)])
    path = write_layers(tmp_path / "nocol.gpkg", toy_layers(lanes_polygons=lanes))
    missing = r"\['speed_limit_mps', 'left_boundary_fid', 'right_boundary_fid'\]"
    with pytest.raises(MapFormatError, match=r"nocol.gpkg: layer 'lanes_polygons' lacks the columns "
                                             + missing):
        NuPlanMap(gpkg_path=path, map_name="x").edge("1000")


def test_lane_fid_must_equal_fid(tmp_path):
    names, rows = toy_layers()["lanes_polygons"][1:]
    rows = [(rows[0][0], 1000, 999, *rows[0][3:]), rows[1]]
    path = write_layers(tmp_path / "m.gpkg", toy_layers(lanes_polygons=("Polygon", names, rows)))
    with pytest.raises(MapFormatError, match=r"'lanes_polygons', fid 1000 has lane_fid 999.*lane_fid == fid"):
        NuPlanMap(gpkg_path=path, map_name="x").edge("1000")


def test_exactly_one_baseline_per_lane(tmp_path):
    kind, names, rows = toy_layers()["baseline_paths"]
    rows = [*rows, (shapely.LineString([(0, 1), (50, 1)]), 15, 1000, None)]
    path = write_layers(tmp_path / "m.gpkg", toy_layers(baseline_paths=(kind, names, rows)))
    m = NuPlanMap(gpkg_path=path, map_name="x")
    with pytest.raises(MapFormatError, match=r"lane 1000 has 2 rows in layer 'baseline_paths', expected"):
        m.edge("1000")
    assert m.edge("2000").outgoing_ids == ()  # other lanes still load

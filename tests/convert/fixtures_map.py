"""Builders for the nuPlan map tests: the toy map, hand-broken GeoPackages, and small in-memory graphs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.raw
import shapely
import shapely.affinity

from explorevla_rl.convert import nuplan_map
from explorevla_rl.convert.nuplan_map import TOY_ORIGIN_XY, NuPlanMap, write_toy_gpkg

OX, OY = TOY_ORIGIN_XY


def at(x: float, y: float = 0.0, heading: float = 0.0) -> np.ndarray:
    """A global rear-axle pose ``[3]`` given relative to the toy map's origin."""
    return np.array([OX + x, OY + y, heading], dtype=np.float64)


def toy_map(tmp_path: Path, **kwargs) -> NuPlanMap:
    """The toy map written under ``tmp_path`` and opened (kwargs go to `write_toy_gpkg`)."""
    path = write_toy_gpkg(tmp_path / "toy" / "map.gpkg", **kwargs)
    return NuPlanMap(gpkg_path=path, map_name="us-nv-las-vegas-strip")


def write_layers(path: Path, layers: dict, *, projected: str | None = "epsg:32611") -> Path:
    """Write ``layers`` (table -> (geometry type, column names, rows of (geometry, *values)), geometry
    relative to the toy origin) in EPSG:32611, plus a ``meta`` table unless ``projected`` is None."""
    sync = pyogrio.get_gdal_config_option("OGR_SQLITE_SYNCHRONOUS")
    pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": "OFF"})  # test files: skip the fsyncs
    try:
        return _write_layers(path, layers, projected)
    finally:
        pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": sync})


def _write_layers(path: Path, layers: dict, projected: str | None) -> Path:
    for name, (kind, names, rows) in layers.items():
        geoms = [shapely.affinity.translate(r[0], OX, OY) for r in rows]
        wkb = shapely.to_wkb(np.array(geoms, dtype=object)) if geoms else np.empty(0, dtype=object)
        values, masks = zip(*(nuplan_map._column([r[1 + k] for r in rows]) for k in range(len(names))))
        pyogrio.raw.write(path, wkb, list(values), list(names), field_mask=list(masks), layer=name,
                          driver="GPKG", geometry_type=kind, crs="EPSG:32611")
    if projected is not None:
        keys = np.array(["projectedCoordSystem"], dtype=object)
        pyogrio.raw.write(path, None, [keys, np.array([projected], dtype=object)], ["key", "value"],
                          layer="meta", driver="GPKG")
    return path


def toy_layers(**changes) -> dict:
    """The toy map's layers with some replaced (``name=(kind, names, rows)``) or dropped (``name=None``)."""
    layers = nuplan_map._toy_layers(False)
    for name, value in changes.items():
        if value is None:
            layers.pop(name)
        else:
            layers[name] = value
    return layers


# ---- a grid city (realistic topology: turns, parallel lanes, many blocks)
SPACING_M = 100.0
HALF_NODE_M = 10.0
LANE_WIDTH_M = 4.0


def grid_city_layers(n: int) -> dict[str, tuple[str, tuple[str, ...], list]]:
    """Layers of an n x n grid city, in the format of `write_layers` (coordinates from (0, 0)).

    Intersections (20 m boxes, 100 m apart) are joined by one-way roadblocks of two 4 m lanes (index 0 on
    the left, right-hand traffic), each with a 5-vertex baseline; every turn but the U-turn is a roadblock
    connector holding two lane connectors (lane k -> lane k; an L-shaped baseline for a turn).
    """
    rb, lanes, paths, rbc, lcs, lc_polys, inter = [], [], [], [], [], [], []
    fid = iter(range(1, 10**9))
    out_of: dict[tuple[int, int], list] = {}
    in_of: dict[tuple[int, int], list] = {}
    for i in range(n):
        for j in range(n):
            c = SPACING_M * np.array([i, j], dtype=np.float64)
            inter.append((shapely.box(*(c - HALF_NODE_M), *(c + HALF_NODE_M)), next(fid)))
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                if not (0 <= i + di < n and 0 <= j + dj < n):
                    continue
                d, left = np.array([di, dj], float), np.array([-dj, di], float)
                a, b = c + HALF_NODE_M * d, c + (SPACING_M - HALF_NODE_M) * d
                block = next(fid)
                corners = [a, b, b - 2 * LANE_WIDTH_M * left, a - 2 * LANE_WIDTH_M * left]
                rb.append((shapely.Polygon(corners), block))
                ends = []
                for k in range(2):
                    lane = next(fid)
                    lo, hi = -(k + 1) * LANE_WIDTH_M, -k * LANE_WIDTH_M
                    ring = [a + hi * left, b + hi * left, b + lo * left, a + lo * left]
                    lanes.append((shapely.Polygon(ring), lane, lane, block, k, 13.4, None, None))
                    mid = -(k + 0.5) * LANE_WIDTH_M * left
                    path = [a + mid + s * (b - a) for s in np.linspace(0.0, 1.0, 5)]
                    paths.append((shapely.LineString(path), next(fid), lane, None))
                    ends.append((lane, path[0], path[-1]))
                out_of.setdefault((i, j), []).append((block, d, ends))
                in_of.setdefault((i + di, j + dj), []).append((block, d, ends))
    for node, incoming in in_of.items():
        for block_in, d_in, ends_in in incoming:
            for block_out, d_out, ends_out in out_of.get(node, []):
                if np.allclose(d_in, -d_out):
                    continue  # no U-turns
                connector = next(fid)
                parts = []
                for (lane_in, _, p_end), (lane_out, p_start, _) in zip(ends_in, ends_out):
                    lc = next(fid)
                    corner = p_end + d_in * float(np.dot(p_start - p_end, d_in))
                    pts = [p_end, p_start] if np.allclose(d_in, d_out) else [p_end, corner, p_start]
                    line = shapely.LineString(pts)
                    poly = line.buffer(LANE_WIDTH_M / 2, cap_style="flat")
                    lcs.append((line, lc, lane_in, lane_out, connector, 8.0, None))
                    lc_polys.append((poly, next(fid), lc, None, None))
                    paths.append((line, next(fid), None, lc))
                    parts.append(poly)
                rbc.append((shapely.union_all(parts), connector, block_in, block_out, None))
    return {
        "lane_groups_polygons": ("Polygon", ("fid",), rb),
        "lane_group_connectors": ("Unknown", ("fid", "from_lane_group_fid", "to_lane_group_fid",
                                              "intersection_fid"), rbc),
        "lanes_polygons": ("Polygon", ("fid", "lane_fid", "lane_group_fid", "lane_index", "speed_limit_mps",
                                       "left_boundary_fid", "right_boundary_fid"), lanes),
        "lane_connectors": ("LineString", ("fid", "exit_lane_fid", "entry_lane_fid",
                                           "lane_group_connector_fid", "speed_limit_mps",
                                           "traffic_light_stop_line_fids"), lcs),
        "gen_lane_connectors_scaled_width_polygons": (
            "Polygon", ("fid", "lane_connector_fid", "left_boundary_fid", "right_boundary_fid"), lc_polys),
        "baseline_paths": ("LineString", ("fid", "lane_fid", "lane_connector_fid"), paths),
        "intersections": ("Polygon", ("fid",), inter),
        "carpark_areas": ("Polygon", ("fid",), []),
        "stop_polygons": ("Polygon", ("fid", "stop_polygon_type_fid"), []),
    }



# ---- in-memory graphs for the searches (they only call `block` / `edge`)
@dataclass
class FakeBlock:
    id: str
    outgoing_ids: tuple
    incoming_ids: tuple
    polygon: object = None
    is_connector: bool = False


@dataclass
class FakeEdge:
    id: str
    roadblock_id: str
    outgoing_ids: tuple
    length_m: float


class FakeGraph:
    """Blocks from ``{id: [successor ids]}`` (multi-edges allowed), incoming edges derived in order."""

    def __init__(self, successors: dict[str, list[str]], polygons: dict | None = None,
                 connectors: set[str] | None = None, edges: dict[str, FakeEdge] | None = None) -> None:
        incoming: dict[str, list[str]] = {b: [] for b in successors}
        for b, nxt in successors.items():
            for n in nxt:
                incoming.setdefault(n, []).append(b)
        polygons = polygons or {}
        connectors = connectors or set()
        self.blocks = {b: FakeBlock(b, tuple(successors.get(b, [])), tuple(incoming[b]), polygons.get(b),
                                    b in connectors) for b in incoming}
        self.edges = edges or {}

    def block(self, block_id: str):
        return self.blocks.get(block_id)

    def edge(self, edge_id: str):
        return self.edges.get(edge_id)


def literal_bfs(graph: FakeGraph, start: str, targets, max_depth: int, forward: bool = True):
    """NAVSIM's roadblock breadth-first search written literally (a queue with level markers, no visited
    set, parents by (id, depth), last writer wins): the path, or None."""
    targets = [targets] if isinstance(targets, str) else list(targets)
    queue = [start, None]
    parent = {(start, 1): None}
    depth = 1
    while queue:
        current = queue.pop(0)
        if depth > max_depth:
            break
        if current is None:
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if current in targets and depth <= max_depth:
            path = [current]
            d = depth
            while parent[(path[-1], d)] is not None:
                path.append(parent[(path[-1], d)])
                d -= 1
            return path[::-1] if forward else path
        block = graph.block(current)
        for nxt in block.outgoing_ids if forward else block.incoming_ids:
            queue.append(nxt)
            parent[(nxt, depth + 1)] = current
    return None

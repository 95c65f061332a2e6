"""The lane graph of a nuPlan map and what NAVSIM's metric caching derives from it for one scene.

* `LaneEdge` (a lane or lane connector) and `Block` (a roadblock or roadblock connector) are the graph nodes
  that `nuplan_map.NuPlanMap` builds from the GeoPackage (the types live in `nuplan_types`; the algorithms
  ask a map only the queries of `nuplan_types.LaneGraph`);
* `load_route` resolves the logged roadblock ids (roadblock first, then roadblock connector);
* `correct_route` repairs the route once from the ego rear-axle pose: a start off the route is joined by a
  backward (or forward) breadth-first search, gaps between consecutive blocks are filled, loops are cut;
* `drivable_map` builds the typed drivable-area excerpt (NAVSIM's ``PDMDrivableMap``);
* `starting_lane` picks the lane the ego starts on;
* `discrete_centerline` runs Dijkstra over the route's lanes and lane connectors and concatenates their
  baseline vertices (junction vertices appear twice, as in NAVSIM);
* `scene_map` puts it together as a `SceneMap`, the map part of a scene.

Every tie-break follows NAVSIM (first minimum, table order, STRtree query order). The breadth-first search
keeps NAVSIM's results (goal and parents) but visits each block once per depth, so it stays linear where the
literal search, which has no visited set, grows exponentially with the depth.

Example:
    >>> import tempfile, numpy as np
    >>> from explorevla_rl.convert.nuplan_map import NuPlanMap, TOY_ORIGIN_XY, write_toy_gpkg
    >>> from explorevla_rl.convert import nuplan_route
    >>> m = NuPlanMap(gpkg_path=write_toy_gpkg(tempfile.mkdtemp() + "/map.gpkg"), map_name="toy")
    >>> pose = np.array([TOY_ORIGIN_XY[0] + 10.0, TOY_ORIGIN_XY[1], 0.0])
    >>> nuplan_route.correct_route(m, ego_pose=pose, route_roadblock_ids=["200"])
    ['100', '300', '200']
    >>> nuplan_route.bfs_blocks(m, "100", ["200"], max_depth=30)
    ['100', '300', '200']
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from explorevla_rl import schema
from explorevla_rl.angles import wrap_angle
from explorevla_rl.convert.nuplan_types import Block, DrivableMap, LaneEdge, LaneGraph, NuPlanLayer, SceneMap
from explorevla_rl.scoring.geometry import EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M, EGO_REAR_AXLE_TO_CENTER_M

__all__ = [
    "BACKWARD_SEARCH_DEPTH",
    "CANDIDATE_DISPLACEMENT_M",
    "CANDIDATE_HEADING_RAD",
    "CENTERLINE_SEARCH_DEPTH",
    "FORWARD_SEARCH_DEPTH",
    "LOOP_AREA_M2",
    "REAR_AXLE_TO_CENTER_M",
    "Block",
    "DrivableMap",
    "LaneEdge",
    "NuPlanLayer",
    "SceneMap",
    "bfs_blocks",
    "correct_route",
    "dijkstra_lanes",
    "discrete_centerline",
    "drivable_map",
    "ego_footprint_polygon",
    "load_route",
    "remove_route_loops",
    "roadblock_candidates",
    "route_lane_ids",
    "scene_map",
    "starting_lane",
]


# --------------------------------------------------------------------------------------------------
# constants of NAVSIM's PDM-Closed
REAR_AXLE_TO_CENTER_M = EGO_REAR_AXLE_TO_CENTER_M  # Pacifica rear axle -> box centre
CANDIDATE_BOX_HALF_M = 1.0  # box around the rear axle for the start-block candidates
CANDIDATE_HEADING_RAD = np.pi / 4
CANDIDATE_DISPLACEMENT_M = 3.0
BACKWARD_SEARCH_DEPTH = 15
FORWARD_SEARCH_DEPTH = 30
LOOP_AREA_M2 = 1.0
CENTERLINE_SEARCH_DEPTH = 30  # roadblocks in the centerline window


# --------------------------------------------------------------------------------------------------
# route
def load_route(nuplan_map: LaneGraph, roadblock_ids: Sequence[str]) -> list[str]:
    """The route ids without repeats (first occurrence kept) that resolve to a roadblock or connector.

    An id the map does not hold is dropped with a warning (nuPlan routes are known to hold a few).

    Raises:
        ValueError: no id of a non-empty route exists in the map.
    """
    ids = list(dict.fromkeys(str(i) for i in roadblock_ids))
    known = [i for i in ids if nuplan_map.block(i) is not None]
    unknown = sorted(set(ids) - set(known), key=ids.index)
    if ids and not known:
        raise ValueError(f"none of the route roadblock ids {ids[:8]} exists in {nuplan_map.path}; check that "
                         "the log's map_location names this map")
    if unknown:
        warnings.warn(f"route roadblock ids {unknown} are not in {nuplan_map.path}; they are left out of the "
                      "route", stacklevel=2)
    return known


def route_lane_ids(nuplan_map: LaneGraph, block_ids: Sequence[str]) -> list[str]:
    """The interior lanes / lane connectors of the route blocks, in route order, without repeats."""
    lanes: dict[str, None] = {}
    for block_id in block_ids:
        for edge_id in nuplan_map.block(block_id).edge_ids:
            lanes.setdefault(edge_id)
    return list(lanes)


def _nearest_vertex(nuplan_map: LaneGraph, edge_id: str, pose: np.ndarray) -> tuple[float, float]:
    """(distance_m, |heading error|_rad) of the baseline vertex of ``edge_id`` nearest the rear axle."""
    path = nuplan_map.edge(edge_id).discrete_path  # [V, 3]
    dist = np.hypot(path[:, 0] - pose[0], path[:, 1] - pose[1])  # [V]
    k = int(np.argmin(dist))
    return float(dist[k]), float(abs(wrap_angle(path[k, 2] - pose[2])))


def roadblock_candidates(nuplan_map: LaneGraph, ego_pose: np.ndarray,
                         route_ids: Sequence[str]) -> tuple[str, list[str]]:
    """(best block id, candidate block ids) for the ego rear-axle pose ``[3]``: blocks within 1 m whose lane
    vertex nearest the ego lies within 3 m and pi/4 (on-route ones first), else the closest block."""
    layers = (NuPlanLayer.ROADBLOCK, NuPlanLayer.ROADBLOCK_CONNECTOR)
    xy = ego_pose[:2]
    found = [b for layer in layers for b in nuplan_map.proximal_ids(xy, CANDIDATE_BOX_HALF_M, layer)]
    if not found:
        found = [hit[0] for layer in layers if (hit := nuplan_map.nearest_id(xy, layer)) is not None]
    if not found:
        raise ValueError(f"{nuplan_map.path} has no roadblock or roadblock connector; it cannot place "
                         "the ego")
    on_route: list[tuple[str, float]] = []
    off_route: list[tuple[str, float]] = []
    closest: list[float] = []
    route = set(route_ids)
    for block_id in found:
        best = np.inf
        for edge_id in nuplan_map.block(block_id).edge_ids:
            dist, heading_error = _nearest_vertex(nuplan_map, edge_id, ego_pose)
            best = min(best, dist)
            if heading_error < CANDIDATE_HEADING_RAD and dist < CANDIDATE_DISPLACEMENT_M:
                (on_route if block_id in route else off_route).append((block_id, dist))
        closest.append(best)
    for chosen in (on_route, off_route):
        if chosen:
            return chosen[int(np.argmin([d for _, d in chosen]))][0], [b for b, _ in chosen]
    return found[int(np.argmin(closest))], found


def bfs_blocks(nuplan_map: LaneGraph, start_id: str, target_ids: Sequence[str] | str, *, max_depth: int,
               forward: bool = True) -> list[str] | None:
    """NAVSIM's breadth-first search over the roadblock graph; the path in driving order, or ``None``.

    The start is depth 1 and is itself a goal when it is a target; a goal counts up to ``max_depth``.
    ``forward=False`` follows incoming edges and returns ``[found, ..., start]``.

    NAVSIM's search queues a block once per path that reaches it and keeps, per (block, depth), the parent
    that queued it last. Each depth is kept here as its distinct blocks in first-queued order, with the rank
    of their last queueing, which gives the same first goal and the same parents.
    """
    targets = {target_ids} if isinstance(target_ids, str) else set(target_ids)
    start = str(start_id)
    level = [start]
    last_rank = {start: 0}
    parents: dict[tuple[str, int], str | None] = {(start, 1): None}
    for depth in range(1, max_depth + 1):
        goal = next((b for b in level if b in targets), None)
        if goal is not None:
            path = [goal]
            while (parent := parents[(path[-1], depth - len(path) + 1)]) is not None:
                path.append(parent)
            return path[::-1] if forward else path
        order: dict[str, None] = {}
        last: dict[str, tuple[int, int]] = {}
        for block_id in level:
            block = nuplan_map.block(block_id)
            for j, nxt in enumerate(block.outgoing_ids if forward else block.incoming_ids):
                if nuplan_map.block(nxt) is None:
                    continue
                order.setdefault(nxt)
                key = (last_rank[block_id], j)
                if nxt not in last or key > last[nxt]:
                    last[nxt] = key
                    parents[(nxt, depth + 1)] = block_id
        if not order:
            return None
        level = list(order)
        ranked = sorted(last, key=last.__getitem__)
        last_rank = {b: r for r, b in enumerate(ranked)}
    return None


def remove_route_loops(nuplan_map: LaneGraph, route_ids: Sequence[str]) -> list[str]:
    """Cut the route before the first roadblock connector that overlaps an earlier one by more than 1 m^2."""
    seen: list = []
    for k, block_id in enumerate(route_ids):
        block = nuplan_map.block(block_id)
        if not block.is_connector:
            continue
        if seen and (shapely.area(shapely.intersection(np.array(seen), block.polygon)) > LOOP_AREA_M2).any():
            return list(route_ids[:k])
        seen.append(block.polygon)
    return list(route_ids)


def correct_route(nuplan_map: LaneGraph, *, ego_pose: np.ndarray,
                  route_roadblock_ids: Sequence[str]) -> list[str]:
    """The corrected route (NAVSIM's ``route_roadblock_correction``, then reloaded without repeats).

    Shapes:
        ego_pose [3] (x, y, heading; global rear axle, float64)
    """
    pose = np.asarray(ego_pose, dtype=np.float64)
    route = load_route(nuplan_map, route_roadblock_ids)
    if not route:
        raise ValueError("the route is empty; NAVSIM scenes need a logged route (roadblock_ids of the "
                         "current frame), see nuplan_route.load_route")
    best, candidates = roadblock_candidates(nuplan_map, pose, route)
    # fix 1: the ego starts off the route
    if best not in route:
        path = bfs_blocks(nuplan_map, route[0], candidates, max_depth=BACKWARD_SEARCH_DEPTH, forward=False)
        if path is not None:
            route = path[:-1] + route
        else:
            path = bfs_blocks(nuplan_map, best, route[:3], max_depth=FORWARD_SEARCH_DEPTH)
            if path is not None:
                route = path + route[route.index(path[-1]) + 1:]
    # fix 2: fill gaps between consecutive blocks
    inserts: list[tuple[int, list[str]]] = []
    for i in range(len(route) - 1):
        if route[i] in nuplan_map.block(route[i + 1]).incoming_ids:
            continue
        path = bfs_blocks(nuplan_map, route[i], [route[i + 1]], max_depth=FORWARD_SEARCH_DEPTH)
        if path is not None and len(path) >= 3:
            inserts.append((i, path[1:-1]))
    offset = 1
    for i, middle in inserts:
        route[i + offset:i + offset] = middle
        offset += len(middle)
    # fix 3: cut loops, then reload
    return list(dict.fromkeys(remove_route_loops(nuplan_map, route)))


def ego_footprint_polygon(ego_pose: np.ndarray) -> shapely.Polygon:
    """The Pacifica box of a rear-axle pose ``[3]`` as a shapely polygon."""
    x, y, heading = (float(v) for v in ego_pose)
    c, s = np.cos(heading), np.sin(heading)
    cx, cy = x + REAR_AXLE_TO_CENTER_M * c, y + REAR_AXLE_TO_CENTER_M * s
    hl, hw = EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M
    corners = ((1, 1), (-1, 1), (-1, -1), (1, -1))  # FL, RL, RR, FR
    return shapely.Polygon([(cx + lo * hl * c - la * hw * s, cy + lo * hl * s + la * hw * c)
                            for lo, la in corners])


def starting_lane(nuplan_map: LaneGraph, *, drivable: DrivableMap, ego_pose: np.ndarray,
                  route_lane_ids: Sequence[str]) -> str | None:
    """The lane the ego starts on (NAVSIM's ``_get_starting_lane``), ``None`` without route lanes.

    Route lanes of the drivable map that touch the rear axle compete on the heading error at their nearest
    baseline vertex; without one, the first route lane containing the box centre wins, else the route lane
    nearest the ego box.
    """
    pose = np.asarray(ego_pose, dtype=np.float64)
    route = set(route_lane_ids)
    touching = [t for t in drivable.intersecting_tokens(shapely.Point(pose[0], pose[1])) if t in route]
    if touching:
        errors = [_nearest_vertex(nuplan_map, t, pose)[1] for t in touching]
        return touching[int(np.argmin(errors))]
    center = shapely.Point(pose[0] + REAR_AXLE_TO_CENTER_M * np.cos(pose[2]),
                           pose[1] + REAR_AXLE_TO_CENTER_M * np.sin(pose[2]))
    footprint = ego_footprint_polygon(pose)
    best, best_distance = None, np.inf
    for lane_id in route_lane_ids:
        polygon = nuplan_map.edge(lane_id).polygon
        if polygon.contains(center):
            return lane_id
        distance = polygon.distance(footprint)
        if distance < best_distance:
            best, best_distance = lane_id, distance
    return best


def dijkstra_lanes(nuplan_map: LaneGraph, *, start_id: str, target_block_id: str,
                   allowed_ids: Sequence[str]) -> tuple[list[str], bool]:
    """NAVSIM's Dijkstra from lane ``start_id`` to any lane of block ``target_block_id``: (path, found).

    The start costs 1, each further edge its baseline length; only ``allowed_ids`` are entered. Without a
    path, the cheapest of the deepest expanded edges ends it.
    """
    allowed = set(allowed_ids)
    frontier, cost, depth = [str(start_id)], [1.0], [1]
    parent: dict[str, str | None] = {frontier[0]: None}
    expanded: list[tuple[str, float, int]] = []
    done: set[str] = set()
    end, found = frontier[0], False
    while frontier:
        k = int(np.argmin(cost))  # first minimum
        edge_id, c, d = frontier.pop(k), cost.pop(k), depth.pop(k)
        edge = nuplan_map.edge(edge_id)
        if edge.roadblock_id == target_block_id:
            end, found = edge_id, True
            break
        expanded.append((edge_id, c, d))
        done.add(edge_id)
        for nxt in edge.outgoing_ids:
            if nxt not in allowed:
                continue
            alt = c + nuplan_map.edge(nxt).length_m
            if nxt not in done and nxt not in frontier:
                parent[nxt] = edge_id
                frontier.append(nxt)
                cost.append(alt)
                depth.append(d + 1)
            elif nxt in frontier and alt < cost[frontier.index(nxt)]:
                j = frontier.index(nxt)
                parent[nxt], cost[j], depth[j] = edge_id, alt, d + 1
    if not found:
        deepest = max(d for _, _, d in expanded)
        at_depth = [(c, e) for e, c, d in expanded if d == deepest]
        end = at_depth[int(np.argmin([c for c, _ in at_depth]))][1]
    path = [end]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1], found


def discrete_centerline(nuplan_map: LaneGraph, *, route_roadblock_ids: Sequence[str],
                        route_lane_ids: Sequence[str], starting_lane_id: str | None,
                        search_depth: int = CENTERLINE_SEARCH_DEPTH) -> np.ndarray:
    """The route centerline ``[C, 3]`` (x, y, heading; global, float64); ``[0, 3]`` without a start lane.

    The target is the last block of the 30-block window from the starting lane's roadblock (or from the
    route start when that roadblock is not on the route).
    """
    if starting_lane_id is None or not route_roadblock_ids:
        return np.zeros((0, 3))
    ids = list(route_roadblock_ids)
    start_block = nuplan_map.edge(starting_lane_id).roadblock_id
    k = ids.index(start_block) if start_block in ids else 0
    target = ids[min(k + search_depth, len(ids)) - 1]
    path, _ = dijkstra_lanes(nuplan_map, start_id=starting_lane_id, target_block_id=target,
                             allowed_ids=route_lane_ids)
    return np.concatenate([nuplan_map.edge(e).discrete_path for e in path], axis=0)  # [C, 3]


# --------------------------------------------------------------------------------------------------
# the PDM excerpt of one scene
def drivable_map(nuplan_map: LaneGraph, *, center_xy, radius_m: float) -> DrivableMap:
    """NAVSIM's typed drivable map around ``center_xy`` (the ego box centre in metric caching).

    The box query runs over roadblocks, roadblock connectors, intersections and carpark areas; the map holds,
    in this order, the roadblocks, the lanes of each roadblock, the lane connectors of each roadblock
    connector, the intersections and the carpark areas. Roadblock-connector polygons are not part of it.
    """
    ids = {layer: nuplan_map.proximal_ids(center_xy, radius_m, layer)
           for layer in (NuPlanLayer.ROADBLOCK, NuPlanLayer.ROADBLOCK_CONNECTOR, NuPlanLayer.INTERSECTION,
                         NuPlanLayer.CARPARK_AREA)}
    out = DrivableMap(tokens=[], layers=[], polygons=[])

    def add(token: str, layer: schema.MapLayer, polygon: BaseGeometry) -> None:
        out.tokens.append(token)
        out.layers.append(int(layer))
        out.polygons.append(polygon)

    roadblocks = [nuplan_map.block(b) for b in ids[NuPlanLayer.ROADBLOCK]]
    connectors = [nuplan_map.block(b) for b in ids[NuPlanLayer.ROADBLOCK_CONNECTOR]]
    for block in roadblocks:
        add(block.id, schema.MapLayer.ROADBLOCK, block.polygon)
    for blocks, layer in ((roadblocks, schema.MapLayer.LANE), (connectors, schema.MapLayer.LANE_CONNECTOR)):
        for block in blocks:
            for edge_id in block.edge_ids:
                add(edge_id, layer, nuplan_map.edge(edge_id).polygon)
    for layer, name, kind in ((NuPlanLayer.INTERSECTION, "intersections", schema.MapLayer.INTERSECTION),
                              (NuPlanLayer.CARPARK_AREA, "carpark_areas", schema.MapLayer.CARPARK_AREA)):
        table = nuplan_map.table(name)
        for ident in ids[layer]:
            add(ident, kind, table.geometry[table.row_of[ident]])
    return out


def scene_map(nuplan_map: LaneGraph, *, ego_pose, route_roadblock_ids: Sequence[str],
              radius_m: float = 100.0) -> SceneMap:
    """The map part of one scene, as NAVSIM's metric caching builds it.

    ``ego_pose`` is the current rear-axle pose ``[3]`` (x, y, heading; global, float64). The route is
    loaded and corrected (`correct_route`), the drivable map is taken around the ego box centre
    (`drivable_map`), then the starting lane (`starting_lane`) and the centerline (`discrete_centerline`)
    follow. Polygons keep the drivable map's order; a MultiPolygon gives one ring per part.

    Raises:
        ValueError: ``ego_pose`` is not 3 finite numbers, or no route id exists in the map.
    """
    pose = np.asarray(ego_pose, dtype=np.float64)
    if pose.shape != (3,) or not np.isfinite(pose).all():
        raise ValueError(f"ego_pose must be [x, y, heading] (3 finite float64, global rear axle), got "
                         f"shape {pose.shape}: {pose.tolist()}")
    with warnings.catch_warnings():  # `correct_route` warns about unknown ids once
        warnings.simplefilter("ignore")
        logged = load_route(nuplan_map, route_roadblock_ids)
    route_ids = correct_route(nuplan_map, ego_pose=pose, route_roadblock_ids=route_roadblock_ids)
    lane_ids = route_lane_ids(nuplan_map, route_ids)
    center = pose[:2] + REAR_AXLE_TO_CENTER_M * np.array([np.cos(pose[2]), np.sin(pose[2])])
    drivable = drivable_map(nuplan_map, center_xy=center, radius_m=radius_m)
    start = starting_lane(nuplan_map, drivable=drivable, ego_pose=pose, route_lane_ids=lane_ids)
    centerline = discrete_centerline(nuplan_map, route_roadblock_ids=route_ids, route_lane_ids=lane_ids,
                                     starting_lane_id=start)
    on_route = set(lane_ids)
    lane_layers = {int(layer) for layer in schema.LANE_LAYERS}
    out = SceneMap(polygon_xy=[], polygon_layer=[], polygon_tokens=[], polygon_on_route=[],
                   centerline=centerline, lane_connector_polygon_index={},
                   speed_limit_mps=None if start is None else nuplan_map.edge(start).speed_limit_mps,
                   route_roadblock_ids=route_ids, starting_lane_id=start, route_lane_ids=lane_ids,
                   logged_route_lane_ids=route_lane_ids(nuplan_map, logged))
    for token, layer, polygon in zip(drivable.tokens, drivable.layers, drivable.polygons):
        if layer == schema.MapLayer.LANE_CONNECTOR:
            out.lane_connector_polygon_index.setdefault(token, len(out.polygon_xy))
        for part in shapely.get_parts(polygon):
            out.polygon_xy.append(shapely.get_coordinates(part.exterior)[:-1])  # [V, 2] open ring
            out.polygon_layer.append(layer)
            out.polygon_tokens.append(token)
            out.polygon_on_route.append(token in on_route and layer in lane_layers)
    return out

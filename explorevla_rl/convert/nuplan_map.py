"""nuPlan vector maps (``map.gpkg``) read with pyogrio and shapely: lane graph, spatial queries, PDM excerpt.

A map is opened by location name under the maps root (``$NUPLAN_MAPS_ROOT``, the folder holding
``nuplan-maps-v1.0.json``); every layer is read once, on first use, and reprojected by GDAL to the map's
projected CRS (``meta.projectedCoordSystem``, a UTM zone), so that map, ego and box coordinates share one
metric frame. Ids are the GeoPackage fids as strings, as the nuPlan devkit uses them.

* `NuPlanMap.open` finds and opens (and caches) one location's map; its `NuPlanMap.edge` and
  `NuPlanMap.block` give the graph nodes (`LaneEdge`, `Block`), its queries follow the devkit's;
* `NuPlanMap.drivable_map` builds NAVSIM's typed drivable-area excerpt (``PDMDrivableMap``);
* `NuPlanMap.scene_map` adds the corrected route, starting lane and discrete centerline, which is
  everything the PDM score needs from the map for one scene (`SceneMap`; the algorithms are in
  `nuplan_route`);
* `write_toy_gpkg` / `write_toy_maps_root` write the small verified test map (docs/nuplan_maps.md).

Example:
    >>> import tempfile, numpy as np
    >>> from explorevla_rl.convert.nuplan_map import NuPlanMap, TOY_ORIGIN_XY, write_toy_maps_root
    >>> root = tempfile.mkdtemp()
    >>> _ = write_toy_maps_root(root)
    >>> nuplan_map = NuPlanMap.open(root, "us-nv-las-vegas-strip")
    >>> pose = np.array([TOY_ORIGIN_XY[0] + 10.0, TOY_ORIGIN_XY[1], 0.0])
    >>> excerpt = nuplan_map.scene_map(ego_pose=pose, route_roadblock_ids=["100", "200"])
    >>> excerpt.polygon_tokens, excerpt.route_roadblock_ids, excerpt.speed_limit_mps
    (['100', '200', '1000', '2000', '3000', '400'], ['100', '300', '200'], 13.4)
"""

from __future__ import annotations

import functools
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.errors
import pyogrio.raw
import shapely
import shapely.affinity
from shapely import STRtree

from explorevla_rl.convert import nuplan_route
from explorevla_rl.convert.nuplan_types import Block, DrivableMap, LaneEdge, NuPlanLayer, SceneMap

__all__ = [
    "MAP_LOCATIONS", "MAP_VERSION", "TOY_MAP_NAME", "TOY_MAP_VERSION", "TOY_ORIGIN_XY", "Block",
    "DrivableMap", "LaneEdge", "MapFormatError", "NuPlanLayer", "NuPlanMap", "SceneMap", "find_map_file",
    "resolve_map_name", "write_toy_gpkg", "write_toy_maps_root",
]

MAP_VERSION = "nuplan-maps-v1.0"
MAP_LOCATIONS = ("sg-one-north", "us-ma-boston", "us-nv-las-vegas-strip", "us-pa-pittsburgh-hazelwood")
_LOCATION_ALIASES = {"las_vegas": "us-nv-las-vegas-strip"}  # OpenScene's `map_location` alias


class MapFormatError(ValueError):
    """A map folder, index or GeoPackage that is missing a file, layer or column, or holds bad values.

    Example:
        >>> isinstance(MapFormatError("map.gpkg: layer 'meta' is missing"), ValueError)
        True
    """


# GeoPackage table -> columns the reader needs (besides the fid and the geometry)
_COLUMNS: dict[str, tuple[str, ...]] = {
    "lanes_polygons": ("lane_fid", "lane_group_fid", "lane_index", "speed_limit_mps",
                       "left_boundary_fid", "right_boundary_fid"),
    "lane_connectors": ("exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "speed_limit_mps",
                        "traffic_light_stop_line_fids"),
    "gen_lane_connectors_scaled_width_polygons": ("lane_connector_fid", "left_boundary_fid",
                                                  "right_boundary_fid"),
    "lane_groups_polygons": (),
    "lane_group_connectors": ("from_lane_group_fid", "to_lane_group_fid", "intersection_fid"),
    "baseline_paths": ("lane_fid", "lane_connector_fid"),
    "intersections": (),
    "carpark_areas": (),
    "stop_polygons": ("stop_polygon_type_fid",),
}
# semantic layer -> (table whose geometry `proximal_ids` tests, table whose geometry `containing_ids` tests)
_QUERY_TABLES = {
    NuPlanLayer.LANE: ("lanes_polygons", "lanes_polygons"),
    NuPlanLayer.LANE_CONNECTOR: ("lane_connectors", "gen_lane_connectors_scaled_width_polygons"),
    NuPlanLayer.ROADBLOCK: ("lane_groups_polygons", "lane_groups_polygons"),
    NuPlanLayer.ROADBLOCK_CONNECTOR: ("lane_group_connectors", "lane_group_connectors"),
    NuPlanLayer.INTERSECTION: ("intersections", "intersections"),
    NuPlanLayer.CARPARK_AREA: ("carpark_areas", "carpark_areas"),
    NuPlanLayer.STOP_LINE: ("stop_polygons", "stop_polygons"),
}


# --------------------------------------------------------------------------------------------------
# finding the file
def resolve_map_name(map_name: str) -> str:
    """The location folder name of ``map_name`` (``"las_vegas"`` -> ``"us-nv-las-vegas-strip"``; a trailing
    ``.gpkg`` is dropped, as the devkit does)."""
    name = str(map_name).removesuffix(".gpkg")
    return _LOCATION_ALIASES.get(name, name)


def find_map_file(maps_root: str | os.PathLike, map_name: str) -> Path:
    """``<maps_root>/<location>/<version>/map.gpkg``, the version read from ``nuplan-maps-v1.0.json``.

    Without the index file, the single ``<maps_root>/<location>/*/map.gpkg`` is used.

    Raises:
        MapFormatError: the root, the index entry or the file is missing (the message says what to fix).
    """
    root = Path(maps_root)
    location = resolve_map_name(map_name)
    if not root.is_dir():
        raise MapFormatError(f"maps root {str(root)!r} is not a folder; pass the nuPlan maps folder (the one "
                             f"holding {MAP_VERSION}.json and one folder per location, $NUPLAN_MAPS_ROOT)")
    index = root / f"{MAP_VERSION}.json"
    if index.is_file():
        try:
            entries = json.loads(index.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise MapFormatError(f"{index}: not valid JSON ({err}); re-download the nuPlan maps") from err
        entry = entries.get(location) if isinstance(entries, dict) else None
        if not isinstance(entry, dict) or not isinstance(entry.get("version"), str):
            known = sorted(entries) if isinstance(entries, dict) else []
            raise MapFormatError(f"{index} has no {{'version': ...}} entry for map {location!r} (it lists "
                                 f"{known}); use one of those names or add the location to the index")
        path = root / location / entry["version"] / "map.gpkg"
        if not path.is_file():
            raise MapFormatError(f"{index} says map {location!r} is version {entry['version']!r}, but {path} "
                                 "does not exist; download that map version or fix the index")
        return path
    found = sorted((root / location).glob("*/map.gpkg"))
    if len(found) != 1:
        raise MapFormatError(f"{root} has no {MAP_VERSION}.json and {len(found)} files "
                             f"{location}/*/map.gpkg (expected exactly one); known locations: "
                             f"{list(MAP_LOCATIONS)}")
    return found[0]


# --------------------------------------------------------------------------------------------------
# reading one layer
def _epsg(path: Path) -> int:
    """The EPSG code of ``meta.projectedCoordSystem`` (``"epsg:32611"`` -> 32611)."""
    if "meta" not in {str(name) for name in pyogrio.list_layers(path)[:, 0]}:
        raise MapFormatError(f"{path}: layer 'meta' is missing; a nuPlan map.gpkg has a key/value table "
                             "'meta' whose row 'projectedCoordSystem' names the UTM zone (e.g. 'epsg:32611')")
    meta, _, _, values = pyogrio.raw.read(path, layer="meta", read_geometry=False)
    fields = list(meta["fields"])
    if "key" not in fields or "value" not in fields:
        raise MapFormatError(f"{path}: layer 'meta' has columns {fields}, expected 'key' and 'value'")
    table = dict(zip(values[fields.index("key")], values[fields.index("value")]))
    text = str(table.get("projectedCoordSystem", ""))
    authority, _, code = text.partition(":")
    if authority.lower() != "epsg" or not code.isdigit():
        raise MapFormatError(f"{path}: meta 'projectedCoordSystem' is {text!r}, expected 'epsg:<code>' "
                             "(the UTM zone of the map, e.g. 'epsg:32611')")
    return int(code)


@dataclass
class _Table:
    """One GeoPackage layer in table order: fids ``[n]``, shapely geometries ``[n]``, columns ``[n]``."""

    name: str
    fids: np.ndarray
    geometry: np.ndarray
    columns: dict[str, np.ndarray]
    row_of: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.row_of = {str(int(f)): i for i, f in enumerate(self.fids)}

    @functools.cached_property
    def tree(self) -> STRtree:
        return STRtree(self.geometry)


def _read_table(path: Path, name: str, epsg: int) -> _Table:
    """Table ``name`` reprojected to ``EPSG:<epsg>`` by GDAL's ``ST_Transform`` (a no-op when stored so)."""
    if name not in {str(n) for n in pyogrio.list_layers(path)[:, 0]}:
        raise MapFormatError(f"{path}: layer {name!r} is missing; a nuPlan map.gpkg holds it with the "
                             f"columns {['fid', *_COLUMNS[name]]} (re-download the map, or add it to a "
                             "hand-made one)")
    info = pyogrio.read_info(path, layer=name)
    missing = [c for c in _COLUMNS[name] if c not in list(info["fields"])]
    if missing:
        raise MapFormatError(f"{path}: layer {name!r} lacks the columns {missing} (it has "
                             f"{list(info['fields'])}); the reader needs {list(_COLUMNS[name])}")
    geometry_name = info["geometry_name"] or "geom"
    if info["features"] and info["crs"] is None:
        raise MapFormatError(f"{path}: layer {name!r} has no CRS; nuPlan layers are stored with EPSG:4326, "
                             "set the layer's SRS when writing it")
    cols = "".join(f', "{c}"' for c in _COLUMNS[name])
    sql = (f'SELECT "{info["fid_column"] or "fid"}"{cols}, ST_Transform("{geometry_name}", {epsg}) AS geom '
           f'FROM "{name}"')
    try:
        _, fids, wkb, values = pyogrio.raw.read(path, sql=sql, return_fids=True, force_2d=True)
    except pyogrio.errors.CRSError as err:
        raise MapFormatError(f"{path}: GDAL cannot reproject layer {name!r} to EPSG:{epsg} ({err}); check "
                             "meta 'projectedCoordSystem' (a UTM zone such as 'epsg:32611')") from err
    geometry = shapely.from_wkb(wkb) if wkb is not None else np.empty(0, dtype=object)
    if len(geometry) and shapely.is_missing(geometry).any():
        bad = int(fids[np.flatnonzero(shapely.is_missing(geometry))[0]])
        raise MapFormatError(f"{path}: layer {name!r}, fid {bad} has no geometry (or GDAL could not "
                             f"reproject it to EPSG:{epsg}); every map object needs one")
    return _Table(name, np.asarray(fids, dtype=np.int64), np.asarray(geometry, dtype=object),
                  dict(zip(_COLUMNS[name], values)))


def _id(value) -> str | None:
    """A foreign-key value as an id string (``12.0`` -> ``"12"``), ``None`` for NULL / NaN."""
    if value is None or (isinstance(value, float) and np.isnan(value)):
        return None
    return str(int(value))


def _speed(value) -> float | None:
    return None if value is None or np.isnan(value) else float(value)


def _id_list(text) -> tuple[str, ...]:
    """``"500, 501"`` -> ``("500", "501")``; NULL / empty -> ``()``."""
    if text is None or (isinstance(text, float) and np.isnan(text)):
        return ()
    return tuple(str(int(float(t))) for t in str(text).replace(" ", "").split(",") if t)


def _group(table: _Table, column: str) -> dict[str, list[int]]:
    """Rows of ``table`` by the id in ``column`` (table order; NULL keys dropped)."""
    out: dict[str, list[int]] = {}
    for row, key in enumerate(table.columns[column]):
        ident = _id(key)
        if ident is not None:
            out.setdefault(ident, []).append(row)
    return out


# --------------------------------------------------------------------------------------------------
class NuPlanMap:
    """One nuPlan location's vector map, layers read lazily and reprojected to its UTM zone.

    Queries follow the devkit: `proximal_ids` (geometry intersects the axis-aligned box ``p +- r``, table
    order), `containing_ids` (strict interior), `nearest_id` (first minimum distance in table order).

    Example:
        >>> import tempfile
        >>> from explorevla_rl.convert.nuplan_map import NuPlanMap, TOY_ORIGIN_XY, write_toy_gpkg
        >>> path = write_toy_gpkg(tempfile.mkdtemp() + "/map.gpkg")
        >>> m = NuPlanMap(gpkg_path=path, map_name="us-nv-las-vegas-strip")
        >>> m.crs, m.edge("1000").outgoing_ids, m.edge("3000").roadblock_id, m.block("300").outgoing_ids
        ('EPSG:32611', ('3000',), '300', ('200',))
        >>> x, y = TOY_ORIGIN_XY[0] + 10.0, TOY_ORIGIN_XY[1]
        >>> m.proximal_ids((x, y), 100.0, NuPlanLayer.ROADBLOCK), m.containing_ids((x, y), NuPlanLayer.LANE)
        (['100', '200'], ['1000'])
    """

    def __init__(self, *, gpkg_path: str | os.PathLike, map_name: str) -> None:
        self.path = Path(gpkg_path)
        if not self.path.is_file():
            raise MapFormatError(f"map file {str(self.path)!r} does not exist; pass a nuPlan map.gpkg")
        self.map_name = resolve_map_name(map_name)
        self.epsg = _epsg(self.path)
        self._tables: dict[str, _Table] = {}
        self._edges: dict[str, LaneEdge] = {}
        self._blocks: dict[str, Block] = {}

    @property
    def crs(self) -> str:
        return f"EPSG:{self.epsg}"

    def __repr__(self) -> str:
        return f"NuPlanMap(map_name={self.map_name!r}, path={str(self.path)!r}, crs={self.crs!r})"

    @classmethod
    def open(cls, maps_root: str | os.PathLike, map_name: str) -> NuPlanMap:
        """The map of ``map_name`` under ``maps_root`` (`find_map_file`); one object per file, cached."""
        path = find_map_file(maps_root, map_name).resolve()
        return _open_cached(str(path), path.stat().st_mtime_ns, resolve_map_name(map_name))

    # ---- tables and graph indices
    def table(self, name: str) -> _Table:
        """The GeoPackage table ``name`` (read on first use)."""
        if name not in self._tables:
            self._tables[name] = _read_table(self.path, name, self.epsg)
        return self._tables[name]

    @functools.cached_property
    def _index(self) -> dict[str, dict[str, list[int]]]:
        lanes = self.table("lanes_polygons")
        lane_fid = lanes.columns["lane_fid"]
        bad = np.flatnonzero(np.asarray(lane_fid, dtype=np.float64) != lanes.fids)
        if len(bad):
            raise MapFormatError(f"{self.path}: layer 'lanes_polygons', fid {int(lanes.fids[bad[0]])} has "
                                 f"lane_fid {lane_fid[bad[0]]}; nuPlan maps have lane_fid == fid")
        connectors = self.table("lane_connectors")
        paths = self.table("baseline_paths")
        return {
            "lane_path": _group(paths, "lane_fid"),
            "connector_path": _group(paths, "lane_connector_fid"),
            "connector_polygon": _group(self.table("gen_lane_connectors_scaled_width_polygons"),
                                        "lane_connector_fid"),
            "lanes_of_block": _group(lanes, "lane_group_fid"),
            "connectors_of_block": _group(connectors, "lane_group_connector_fid"),
            "lane_out": _group(connectors, "exit_lane_fid"),
            "lane_in": _group(connectors, "entry_lane_fid"),
            "block_out": _group(self.table("lane_group_connectors"), "from_lane_group_fid"),
            "block_in": _group(self.table("lane_group_connectors"), "to_lane_group_fid"),
        }

    def _one(self, index: str, ident: str, what: str, table: str) -> int:
        rows = self._index[index].get(ident, [])
        if len(rows) != 1:
            raise MapFormatError(f"{self.path}: {what} {ident} has {len(rows)} rows in layer {table!r}, "
                                 "expected exactly one")
        return rows[0]

    def _baseline(self, index: str, ident: str) -> shapely.LineString:
        what = "lane" if index == "lane_path" else "lane connector"
        path = self.table("baseline_paths").geometry[self._one(index, ident, what, "baseline_paths")]
        if not isinstance(path, shapely.LineString) or path.length <= 0:
            raise MapFormatError(f"{self.path}: the baseline path of {what} {ident} is not a LineString of "
                                 f"positive length (got {path.geom_type}, length {path.length:g} m)")
        return path

    def _fids(self, table: str, rows: list[int]) -> tuple[str, ...]:
        fids = self.table(table).fids
        return tuple(str(int(fids[r])) for r in rows)

    # ---- objects
    def edge(self, edge_id: str) -> LaneEdge | None:
        """The lane with id ``edge_id``, else the lane connector, else ``None``."""
        edge_id = str(edge_id)
        if edge_id not in self._edges:
            built = self._lane(edge_id) if edge_id in self.table("lanes_polygons").row_of else None
            if built is None and edge_id in self.table("lane_connectors").row_of:
                built = self._connector(edge_id)
            if built is None:
                return None
            self._edges[edge_id] = built
        return self._edges[edge_id]

    def _lane(self, lane_id: str) -> LaneEdge:
        lanes = self.table("lanes_polygons")
        row, c = lanes.row_of[lane_id], lanes.columns
        return LaneEdge(
            id=lane_id, layer=NuPlanLayer.LANE, roadblock_id=_id(c["lane_group_fid"][row]) or "",
            polygon=lanes.geometry[row], baseline=self._baseline("lane_path", lane_id),
            speed_limit_mps=_speed(c["speed_limit_mps"][row]),
            incoming_ids=self._fids("lane_connectors", self._index["lane_in"].get(lane_id, [])),
            outgoing_ids=self._fids("lane_connectors", self._index["lane_out"].get(lane_id, [])),
            lane_index=None if _id(c["lane_index"][row]) is None else int(c["lane_index"][row]),
            left_boundary_id=_id(c["left_boundary_fid"][row]),
            right_boundary_id=_id(c["right_boundary_fid"][row]),
        )

    def _connector(self, connector_id: str) -> LaneEdge:
        table = self.table("lane_connectors")
        row, c = table.row_of[connector_id], table.columns
        polygons = self.table("gen_lane_connectors_scaled_width_polygons")
        prow = self._one("connector_polygon", connector_id, "lane connector",
                         "gen_lane_connectors_scaled_width_polygons")
        exit_id, entry_id = _id(c["exit_lane_fid"][row]), _id(c["entry_lane_fid"][row])
        return LaneEdge(
            id=connector_id, layer=NuPlanLayer.LANE_CONNECTOR,
            roadblock_id=_id(c["lane_group_connector_fid"][row]) or "", polygon=polygons.geometry[prow],
            baseline=self._baseline("connector_path", connector_id),
            speed_limit_mps=_speed(c["speed_limit_mps"][row]),
            incoming_ids=() if exit_id is None else (exit_id,),
            outgoing_ids=() if entry_id is None else (entry_id,),
            left_boundary_id=_id(polygons.columns["left_boundary_fid"][prow]),
            right_boundary_id=_id(polygons.columns["right_boundary_fid"][prow]),
            stop_line_ids=_id_list(c["traffic_light_stop_line_fids"][row]),
        )

    def block(self, block_id: str) -> Block | None:
        """The roadblock with id ``block_id``, else the roadblock connector (devkit order), else None."""
        block_id, index = str(block_id), self._index
        if block_id not in self._blocks:
            roadblocks, connectors = self.table("lane_groups_polygons"), self.table("lane_group_connectors")
            if block_id in roadblocks.row_of:
                built = Block(
                    id=block_id, layer=NuPlanLayer.ROADBLOCK,
                    polygon=roadblocks.geometry[roadblocks.row_of[block_id]],
                    edge_ids=self._fids("lanes_polygons", index["lanes_of_block"].get(block_id, [])),
                    incoming_ids=self._fids("lane_group_connectors", index["block_in"].get(block_id, [])),
                    outgoing_ids=self._fids("lane_group_connectors", index["block_out"].get(block_id, [])),
                )
            elif block_id in connectors.row_of:
                row, c = connectors.row_of[block_id], connectors.columns
                src, dst = _id(c["from_lane_group_fid"][row]), _id(c["to_lane_group_fid"][row])
                built = Block(
                    id=block_id, layer=NuPlanLayer.ROADBLOCK_CONNECTOR, polygon=connectors.geometry[row],
                    edge_ids=self._fids("lane_connectors", index["connectors_of_block"].get(block_id, [])),
                    incoming_ids=() if src is None else (src,), outgoing_ids=() if dst is None else (dst,),
                    intersection_id=_id(c["intersection_fid"][row]),
                )
            else:
                return None
            self._blocks[block_id] = built
        return self._blocks[block_id]

    def adjacent_lane_ids(self, lane_id: str) -> tuple[str | None, str | None]:
        """(left, right) neighbours of a lane: lanes of its roadblock with ``lane_index`` -1 / +1."""
        lane = self.edge(lane_id)
        if lane is None or lane.layer != NuPlanLayer.LANE:
            raise KeyError(f"{lane_id!r} is not a lane of {self.path}")
        block = self.block(lane.roadblock_id)
        siblings = [self.edge(e) for e in (block.edge_ids if block is not None else ())]
        by_index = {s.lane_index: s.id for s in siblings if s is not None}
        return by_index.get(lane.lane_index - 1), by_index.get(lane.lane_index + 1)

    def stop_line_ids(self, connector_id: str) -> list[str]:
        """The connector's stop lines as the devkit filters them: listed ones that intersect its baseline,
        else the listed one nearest the baseline's first vertex."""
        edge = self.edge(connector_id)
        if edge is None or edge.layer != NuPlanLayer.LANE_CONNECTOR:
            raise KeyError(f"{connector_id!r} is not a lane connector of {self.path}")
        stops = self.table("stop_polygons")
        listed = [s for s in edge.stop_line_ids if s in stops.row_of]
        if not listed:
            return []
        geoms = stops.geometry[[stops.row_of[s] for s in listed]]
        hits = [s for s, g in zip(listed, geoms) if g.intersects(edge.baseline)]
        if hits:
            return hits
        first = shapely.Point(shapely.get_coordinates(edge.baseline)[0])
        return [listed[int(np.argmin(shapely.distance(geoms, first)))]]

    # ---- spatial queries
    def _ids_of(self, table: _Table, layer: NuPlanLayer, rows: np.ndarray) -> list[str]:
        rows = np.sort(rows)
        if layer == NuPlanLayer.LANE_CONNECTOR and table.name != "lane_connectors":
            return [str(int(v)) for v in table.columns["lane_connector_fid"][rows]]
        return [str(int(f)) for f in table.fids[rows]]

    def proximal_ids(self, xy, radius_m: float, layer: NuPlanLayer) -> list[str]:
        """Ids whose geometry intersects the box ``[x - r, x + r] x [y - r, y + r]``, in table order."""
        table = self.table(_QUERY_TABLES[NuPlanLayer(layer)][0])
        x, y = float(xy[0]), float(xy[1])
        box = shapely.box(x - radius_m, y - radius_m, x + radius_m, y + radius_m)
        return self._ids_of(table, NuPlanLayer(layer), table.tree.query(box, predicate="intersects"))

    def containing_ids(self, xy, layer: NuPlanLayer) -> list[str]:
        """Ids whose geometry contains the point (strict interior), in table order."""
        table = self.table(_QUERY_TABLES[NuPlanLayer(layer)][1])
        point = shapely.Point(float(xy[0]), float(xy[1]))
        return self._ids_of(table, NuPlanLayer(layer), table.tree.query(point, predicate="within"))

    def containing_id(self, xy, layer: NuPlanLayer) -> str | None:
        """The one id whose geometry contains the point, ``None`` if none (the devkit's
        ``get_one_map_object``); a ``ValueError`` if several do."""
        ids = self.containing_ids(xy, layer)
        if len(ids) > 1:
            raise ValueError(f"{len(ids)} {NuPlanLayer(layer).name} objects {ids} contain the point "
                             f"({float(xy[0])}, {float(xy[1])}) in {self.path}; use containing_ids")
        return ids[0] if ids else None

    def nearest_id(self, xy, layer: NuPlanLayer) -> tuple[str, float] | None:
        """``(id, distance_m)`` of the layer's geometry nearest the point (first in table order on ties),
        ``None`` for an empty layer."""
        table = self.table(_QUERY_TABLES[NuPlanLayer(layer)][1])
        if not len(table.fids):
            return None
        point = shapely.Point(float(xy[0]), float(xy[1]))
        rows, dist = table.tree.query_nearest(point, return_distance=True)  # every row at the minimum
        return self._ids_of(table, NuPlanLayer(layer), np.array([int(np.min(rows))]))[0], float(dist[0])

    # ---- PDM excerpt (built in `nuplan_route`)
    def drivable_map(self, center_xy, radius_m: float) -> DrivableMap:
        """NAVSIM's typed drivable map around ``center_xy`` (`nuplan_route.drivable_map`)."""
        return nuplan_route.drivable_map(self, center_xy=center_xy, radius_m=radius_m)

    def scene_map(self, *, ego_pose, route_roadblock_ids: list[str], radius_m: float = 100.0) -> SceneMap:
        """The map part of one scene, as NAVSIM's metric caching builds it (`nuplan_route.scene_map`)."""
        return nuplan_route.scene_map(self, ego_pose=ego_pose, route_roadblock_ids=route_roadblock_ids,
                                      radius_m=radius_m)


@functools.lru_cache(maxsize=8)
def _open_cached(path: str, mtime_ns: int, map_name: str) -> NuPlanMap:
    return NuPlanMap(gpkg_path=path, map_name=map_name)


# --------------------------------------------------------------------------------------------------
# the verified toy map (docs/nuplan_maps.md)
TOY_MAP_NAME = "us-nv-las-vegas-strip"
TOY_MAP_VERSION = "9.15.1915"
TOY_ORIGIN_XY = (664000.0, 3999000.0)  # EPSG:32611
_TOY_EPSG = 32611


def _toy_layers(second_lane: bool) -> dict[str, tuple[str, tuple[str, ...], list[tuple]]]:
    """table -> (geometry type, column names, rows of (geometry relative to the origin, *values))."""
    box, line = shapely.box, shapely.LineString
    lanes = [(box(0, -2, 50, 2), 1000, 1000, 100, 0, 13.4, 1, 2),
             (box(60, -2, 110, 2), 2000, 2000, 200, 0, None, 3, 4)]
    paths = [(line([(0, 0), (25, 0), (50, 0)]), 11, 1000, None), (line([(60, 0), (110, 0)]), 12, 2000, None),
             (line([(50, 0), (60, 0)]), 13, None, 3000)]
    bounds = [line([(x0, y), (x1, y)]) for x0, x1 in ((0, 50), (60, 110), (50, 60)) for y in (2, -2)]
    if second_lane:  # lane 1001 (index 1, y -6..-2) in roadblock 100
        lanes.append((box(0, -6, 50, -2), 1001, 1001, 100, 1, 13.4, 2, 7))
        paths.append((line([(0, -4), (50, -4)]), 14, 1001, None))
        bounds.append(line([(0, -6), (50, -6)]))
    polygon, fid_only = "Polygon", ("fid",)
    return {
        "lane_groups_polygons": (polygon, fid_only, [(box(0, -6 if second_lane else -2, 50, 2), 100),
                                                     (box(60, -2, 110, 2), 200)]),
        "lane_group_connectors": (
            polygon, ("fid", "from_lane_group_fid", "to_lane_group_fid", "intersection_fid"),
            [(box(50, -2, 60, 2), 300, 100, 200, 400)]),
        "lanes_polygons": (polygon, ("fid", "lane_fid", "lane_group_fid", "lane_index", "speed_limit_mps",
                                     "left_boundary_fid", "right_boundary_fid"), lanes),
        "lane_connectors": (
            "LineString", ("fid", "exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid",
                           "speed_limit_mps", "traffic_light_stop_line_fids"),
            [(line([(50, 0), (60, 0)]), 3000, 1000, 2000, 300, 8.0, "500")]),
        "gen_lane_connectors_scaled_width_polygons": (
            polygon, ("fid", "lane_connector_fid", "left_boundary_fid", "right_boundary_fid"),
            [(box(50, -2, 60, 2), 3100, 3000, 5, 6)]),
        "baseline_paths": ("LineString", ("fid", "lane_fid", "lane_connector_fid"), paths),
        "boundaries": ("LineString", fid_only, [(g, i + 1) for i, g in enumerate(bounds)]),
        "intersections": (polygon, fid_only, [(box(50, -2, 60, 2).buffer(1.0), 400)]),
        "stop_polygons": (polygon, ("fid", "stop_polygon_type_fid"), [(box(49, -2, 50, 2), 500, 2)]),
        **{name: (polygon, fid_only, []) for name in (
            "carpark_areas", "road_segments", "generic_drivable_areas", "crosswalks", "walkways")},
    }


def _column(values: list) -> tuple[np.ndarray, np.ndarray | None]:
    """A column for ``pyogrio.raw.write`` and its NULL mask (``None`` when no value is NULL)."""
    nulls = np.array([v is None for v in values], dtype=bool)
    present = [v for v in values if v is not None]
    if present and isinstance(present[0], str):
        return np.array(values, dtype=object), None
    kind = np.float64 if any(isinstance(v, float) for v in present) else np.int64
    return np.array([0 if v is None else v for v in values], dtype=kind), (nulls if nulls.any() else None)


def write_toy_gpkg(path: str | os.PathLike, *, second_lane: bool = False, wgs84: bool = True) -> Path:
    """Write the toy ``map.gpkg`` of docs/nuplan_maps.md at ``path`` and return it.

    Two roadblocks (100, 200) joined by roadblock connector 300 in intersection 400, lanes 1000 and 2000,
    lane connector 3000 (traffic light, stop line 500), around `TOY_ORIGIN_XY` in EPSG:32611. Layers are
    stored in EPSG:4326 like the real files (``wgs84=False`` stores them in EPSG:32611); ``second_lane``
    adds lane 1001 (index 1, y -6..-2) to roadblock 100.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    sync = pyogrio.get_gdal_config_option("OGR_SQLITE_SYNCHRONOUS")
    pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": "OFF"})  # a test file: skip the fsyncs
    try:
        _write_toy_layers(path, second_lane=second_lane, wgs84=wgs84)
    finally:
        pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": sync})
    return path


def _write_toy_layers(path: Path, *, second_lane: bool, wgs84: bool) -> None:
    ox, oy = TOY_ORIGIN_XY
    with tempfile.TemporaryDirectory() as tmp:
        for name, (kind, names, rows) in _toy_layers(second_lane).items():
            geoms = [shapely.affinity.translate(row[0], ox, oy) for row in rows]
            wkb = shapely.to_wkb(np.array(geoms, dtype=object)) if geoms else np.empty(0, dtype=object)
            values, masks = zip(*(_column([row[1 + k] for row in rows]) for k in range(len(names))))
            crs = f"EPSG:{_TOY_EPSG}"
            if wgs84:  # GDAL reprojects the geometry, as the real files are stored
                utm, crs = Path(tmp) / f"{name}.gpkg", "EPSG:4326"
                pyogrio.raw.write(utm, wkb, [values[0]], ["fid"], layer=name, driver="GPKG",
                                  geometry_type=kind, crs=f"EPSG:{_TOY_EPSG}")
                sql = f'SELECT fid, ST_Transform(geom, 4326) AS geom FROM "{name}"'
                _, fids, projected, _ = pyogrio.raw.read(utm, sql=sql, return_fids=True)  # in fid order
                by_fid = dict(zip(fids.tolist(), projected if projected is not None else []))
                wkb = np.array([by_fid[f] for f in values[0].tolist()], dtype=object)
            pyogrio.raw.write(path, wkb, list(values), list(names), field_mask=list(masks), layer=name,
                              driver="GPKG", geometry_type=kind, crs=crs)
    keys = np.array(["geographicCoordSystem", "projectedCoordSystem"], dtype=object)
    pyogrio.raw.write(path, None, [keys, np.array(["epsg:4326", f"epsg:{_TOY_EPSG}"], dtype=object)],
                      ["key", "value"], layer="meta", driver="GPKG")


def write_toy_maps_root(root: str | os.PathLike, *, map_name: str = TOY_MAP_NAME,
                        version: str = TOY_MAP_VERSION, second_lane: bool = False) -> Path:
    """Write a maps root with ``nuplan-maps-v1.0.json`` and the toy map as ``<map_name>/<version>/map.gpkg``
    (for `NuPlanMap.open`); return the GeoPackage path."""
    root = Path(root)
    gpkg = write_toy_gpkg(root / map_name / version / "map.gpkg", second_lane=second_lane)
    (root / f"{MAP_VERSION}.json").write_text(json.dumps({map_name: {"version": version, "layers": {}}}))
    return gpkg

"""The nuPlan map types shared by the map reader (`nuplan_map`) and the route algorithms (`nuplan_route`).

* `NuPlanLayer`: the devkit's layer ids this project queries;
* `LaneEdge` and `Block`: the nodes of the lane graph that `nuplan_map.NuPlanMap` builds from a GeoPackage;
* `DrivableMap` and `SceneMap`: what `nuplan_route` derives from the graph for one scene;
* `LaneGraph`: the queries the route algorithms ask of a map (what `nuplan_map.NuPlanMap` answers), so that
  `nuplan_route` needs the reader's interface, not its module.

Example:
    >>> NuPlanLayer.ROADBLOCK.name, int(NuPlanLayer.LANE)
    ('ROADBLOCK', 0)
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import shapely
from shapely import STRtree
from shapely.geometry.base import BaseGeometry

__all__ = ["Block", "DrivableMap", "LaneEdge", "LaneGraph", "NuPlanLayer", "SceneMap"]


class NuPlanLayer(IntEnum):
    """The nuPlan devkit's ``SemanticMapLayer`` values of the layers this reader answers queries for.

    Example:
        >>> NuPlanLayer(17).name, int(NuPlanLayer.LANE_CONNECTOR)
        ('ROADBLOCK', 11)
    """

    LANE = 0
    INTERSECTION = 1
    STOP_LINE = 2
    LANE_CONNECTOR = 11
    CARPARK_AREA = 15
    ROADBLOCK = 17
    ROADBLOCK_CONNECTOR = 18


# --------------------------------------------------------------------------------------------------
# graph nodes
@dataclass(frozen=True)
class LaneEdge:
    """A lane (``lanes_polygons``) or lane connector (``lane_connectors``): a node of the lane graph.

    ``roadblock_id`` is the lane group (lane) or lane group connector (connector); incoming / outgoing ids
    are lane connectors for a lane and ``[exit lane]`` / ``[entry lane]`` for a connector.
    ``stop_line_ids`` lists the connector's ``traffic_light_stop_line_fids``.

    Example:
        >>> import shapely
        >>> edge = LaneEdge(id="7", layer=NuPlanLayer.LANE, roadblock_id="1", polygon=shapely.box(0, 0, 4, 4),
        ...                 baseline=shapely.LineString([(0, 0), (2, 0), (2, 2)]), speed_limit_mps=None)
        >>> edge.discrete_path.round(4).tolist()
        [[0.0, 0.0, 0.0], [2.0, 0.0, 1.5708], [2.0, 2.0, 1.5708]]
    """

    id: str
    layer: NuPlanLayer
    roadblock_id: str
    polygon: BaseGeometry
    baseline: shapely.LineString
    speed_limit_mps: float | None
    incoming_ids: tuple[str, ...] = ()
    outgoing_ids: tuple[str, ...] = ()
    lane_index: int | None = None
    left_boundary_id: str | None = None
    right_boundary_id: str | None = None
    stop_line_ids: tuple[str, ...] = ()

    @property
    def has_traffic_light(self) -> bool:
        """A lane connector with stop lines listed (the devkit's ``has_traffic_lights``)."""
        return bool(self.stop_line_ids)

    @property
    def length_m(self) -> float:
        return float(self.baseline.length)

    @functools.cached_property
    def discrete_path(self) -> np.ndarray:
        """The baseline's vertices as poses ``[V, 3]`` (x, y, heading to the next vertex; the last vertex
        repeats the previous heading), float64."""
        xy = shapely.get_coordinates(self.baseline)  # [V, 2]
        d = np.diff(xy, axis=0)  # [V-1, 2]
        heading = np.arctan2(d[:, 1], d[:, 0])
        return np.column_stack([xy, np.append(heading, heading[-1:])])


@dataclass(frozen=True)
class Block:
    """A roadblock (``lane_groups_polygons``) or roadblock connector (``lane_group_connectors``).

    Example:
        >>> import shapely
        >>> Block(id="300", layer=NuPlanLayer.ROADBLOCK_CONNECTOR, polygon=shapely.box(0, 0, 1, 1),
        ...       edge_ids=("3000",), incoming_ids=("100",), outgoing_ids=("200",)).is_connector
        True
    """

    id: str
    layer: NuPlanLayer
    polygon: BaseGeometry
    edge_ids: tuple[str, ...]
    incoming_ids: tuple[str, ...]
    outgoing_ids: tuple[str, ...]
    intersection_id: str | None = None

    @property
    def is_connector(self) -> bool:
        return self.layer == NuPlanLayer.ROADBLOCK_CONNECTOR


@dataclass
class DrivableMap:
    """NAVSIM's ``PDMDrivableMap``: tokens, `schema.MapLayer` types and shapely polygons, in build order.

    Example:
        >>> import shapely
        >>> dm = DrivableMap(tokens=["1", "2"], layers=[0, 1], polygons=[shapely.box(0, 0, 2, 2),
        ...                                                            shapely.box(1, 1, 3, 3)])
        >>> dm.intersecting_tokens(shapely.Point(1.5, 1.5))
        ['1', '2']
    """

    tokens: list[str]
    layers: list[int]
    polygons: list[BaseGeometry]

    @functools.cached_property
    def tree(self) -> STRtree:
        return STRtree(self.polygons)

    def intersecting_tokens(self, geometry: BaseGeometry) -> list[str]:
        """Tokens of the polygons intersecting ``geometry``, in STRtree query order (as NAVSIM's
        ``PDMOccupancyMap.intersects``)."""
        return [self.tokens[i] for i in self.tree.query(geometry, predicate="intersects")]


@dataclass
class SceneMap:
    """What one scene takes from the map: the drivable excerpt as open rings, route and centerline.

    ``route_lane_ids`` are the corrected route's lanes and lane connectors (what ``polygon_on_route``
    marks); ``logged_route_lane_ids`` those of the route as logged (NAVSIM v2 takes the red lights of its
    evaluation from these).

    Shapes:
        polygon_xy: list of Q arrays [V, 2] float64 (open rings, global; a MultiPolygon gives one ring per
        part, all with its token); centerline [C, 3] float64 (x, y, heading, global).

    Example:
        >>> import numpy as np
        >>> sm = SceneMap(polygon_xy=[np.zeros((3, 2))], polygon_layer=[1], polygon_tokens=["7"],
        ...               polygon_on_route=[True], centerline=np.zeros((0, 3)),
        ...               lane_connector_polygon_index={}, speed_limit_mps=None, route_roadblock_ids=["1"],
        ...               starting_lane_id="7")
        >>> sm.polygon_tokens, sm.route_lane_ids
        (['7'], [])
    """

    polygon_xy: list[np.ndarray]
    polygon_layer: list[int]
    polygon_tokens: list[str]
    polygon_on_route: list[bool]
    centerline: np.ndarray
    lane_connector_polygon_index: dict[str, int]
    speed_limit_mps: float | None
    route_roadblock_ids: list[str]
    starting_lane_id: str | None
    route_lane_ids: list[str] = field(default_factory=list)
    logged_route_lane_ids: list[str] = field(default_factory=list)


class LaneGraph(Protocol):
    """The map queries of the route algorithms (`nuplan_route`); `nuplan_map.NuPlanMap` implements them.

    Example:
        >>> import tempfile
        >>> from explorevla_rl.convert.nuplan_map import NuPlanMap, write_toy_gpkg
        >>> path = write_toy_gpkg(tempfile.mkdtemp() + "/map.gpkg")
        >>> m: LaneGraph = NuPlanMap(gpkg_path=path, map_name="toy")
        >>> m.block("300").is_connector, m.edge("3000").layer.name
        (True, 'LANE_CONNECTOR')
    """

    @property
    def path(self) -> Path: ...

    def edge(self, edge_id: str) -> LaneEdge | None: ...

    def block(self, block_id: str) -> Block | None: ...

    def proximal_ids(self, xy, radius_m: float, layer: NuPlanLayer) -> list[str]: ...

    def nearest_id(self, xy, layer: NuPlanLayer) -> tuple[str, float] | None: ...

    def table(self, name: str) -> Any:
        """One GeoPackage layer in table order (``geometry`` [n], ``row_of`` id -> row)."""
        ...

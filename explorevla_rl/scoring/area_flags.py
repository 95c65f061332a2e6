"""The ego-area flags of the PDM scorer: multiple lanes, non-drivable area, oncoming traffic, intersections.

Every step's ego corners, box centre and rear axle are tested against the scene's map polygons
(`area_polygons.polygon_pair_bits`); each (step, polygon) entry adds to nine per-step counts through a
table lookup on (polygon role, inside bits), and the flags follow from the counts.

Example:
    >>> from explorevla_rl.scoring.area_flags import EgoAreaIndex
    >>> [int(i) for i in EgoAreaIndex]
    [0, 1, 2]
"""

from __future__ import annotations

from enum import IntEnum

import torch

from explorevla_rl import schema
from explorevla_rl.scoring import geometry
from explorevla_rl.scoring.area_polygons import polygon_pair_bits
from explorevla_rl.scoring.context import MetricContext

__all__ = ["EgoAreaIndex", "ego_areas"]


class EgoAreaIndex(IntEnum):
    """Columns of the ego-area flags (`ego_areas`' first output ``[n, 41, 3]``).

    Example:
        >>> import torch
        >>> areas = torch.zeros(1, 41, 3, dtype=torch.bool)
        >>> areas[0, 7, EgoAreaIndex.NON_DRIVABLE_AREA] = True
        >>> areas[..., EgoAreaIndex.NON_DRIVABLE_AREA].any(-1).tolist()  # DAC 0: one step off the road
        [True]
    """

    MULTIPLE_LANES = 0
    NON_DRIVABLE_AREA = 1
    ONCOMING_TRAFFIC = 2


# point columns of the per-step point groups passed to the polygon test
_CENTER, _REAR = 4, 5
_NUM_POINTS = 6
# polygon roles (bits of a role code) and the per-step counts ego_areas accumulates (fields)
_LANE, _DRIVABLE, _INTERSECTION, _ROUTE_LANE = 1, 2, 4, 8
_F_LANE_ANY, _F_LANE_ALL, _F_CORNER0, _F_ROUTE_CENTER, _F_INTER_CENTER, _F_INTER_REAR = 0, 1, 2, 6, 7, 8
_NUM_FIELDS = 9


def _area_fields() -> torch.Tensor:
    """Which counts a (group, polygon) entry adds to, by role code and inside bits: bool ``[16, 64, 9]``."""
    role = torch.arange(16)[:, None]  # [16, 1]
    bits = torch.arange(1 << _NUM_POINTS)[None, :]  # [1, 64]
    corners = bits & 15
    lane, drivable = (role & _LANE) > 0, (role & _DRIVABLE) > 0
    inter, route = (role & _INTERSECTION) > 0, (role & _ROUTE_LANE) > 0
    center, rear = ((bits >> _CENTER) & 1) == 1, ((bits >> _REAR) & 1) == 1
    fields = [lane & (corners > 0), lane & (corners == 15)]
    fields += [drivable & (((corners >> c) & 1) == 1) for c in range(4)]
    fields += [route & center, inter & center, inter & rear]
    return torch.stack(torch.broadcast_tensors(*fields), -1)


_AREA_FIELDS = _area_fields()


def ego_areas(
    states: torch.Tensor, scene_index: torch.Tensor, ctx: MetricContext, *, ego: geometry.OBB | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Multiple-lanes / non-drivable / oncoming flags and intersection flags of every step.

    Each (step, polygon) entry of the polygon test adds its contributions to nine per-step counts (lane
    polygons holding a corner, lane polygons holding all four, drivable polygons holding corner c, on-route
    lanes holding the centre, intersections holding the centre / the rear axle), packed as bit fields of
    one or a few int64 words: a table lookup and one ``index_add_`` per word.

    ``ego`` (`geometry.ego_obb` of the states) saves recomputing the boxes.

    Shapes:
        states [n, 41, 11] (local) -> areas bool [n, 41, 3] (`EgoAreaIndex`),
        center_in_intersection bool [n, 41], rear_axle_in_intersection bool [n, 41]
    """
    n = states.shape[0]
    device = states.device
    # corners FL, RL, RR, FR, box centre and rear axle, per axis (the arithmetic of `ego_footprint`)
    box = geometry.ego_obb(states[..., :3]) if ego is None else ego  # fields [n, 41]
    hl, hw = geometry.EGO_HALF_LENGTH_M, geometry.EGO_HALF_WIDTH_M
    lon = torch.tensor([hl, -hl, -hl, hl], dtype=states.dtype, device=device)  # [4]
    lat = torch.tensor([hw, hw, -hw, -hw], dtype=states.dtype, device=device)
    cx, cy, cos, sin = (x[..., None] for x in (box.cx, box.cy, box.cos, box.sin))  # [n, 41, 1]
    px = torch.cat([cx + lon * cos - lat * sin, cx, states[..., 0, None]], -1)  # [n, 41, 6]
    py = torch.cat([cy + lon * sin + lat * cos, cy, states[..., 1, None]], -1)
    group, pid, bits = polygon_pair_bits((px, py), scene_index, ctx.polygons, bounds=box)  # [M] each
    layer = ctx.polygon_layer.reshape(-1)  # [B * Q]
    role = ((layer == int(schema.MapLayer.LANE)) | (layer == int(schema.MapLayer.LANE_CONNECTOR))).to(
        torch.int64
    ) * _LANE
    for lay in schema.DRIVABLE_LAYERS:
        role = role | (layer == int(lay)).to(torch.int64) * _DRIVABLE
    role = role | (layer == int(schema.MapLayer.INTERSECTION)).to(torch.int64) * _INTERSECTION
    role = role | (ctx.polygon_on_route.reshape(-1) & ((role & _LANE) > 0)).to(torch.int64) * _ROUTE_LANE
    code = torch.index_select(role, 0, pid) * (1 << _NUM_POINTS) + bits  # [M]
    # a count is at most the number of polygons of a scene: `width` bits per field
    width = max(1, int(ctx.polygon_layer.shape[1]).bit_length())
    per_word = 63 // width
    T = states.shape[1]
    size = n * T
    counts = []
    fields = _AREA_FIELDS.to(device).reshape(-1, _NUM_FIELDS).to(torch.int64)  # [16 * 64, 9]
    mask = (1 << width) - 1
    for f0 in range(0, _NUM_FIELDS, per_word):
        f = torch.arange(f0, min(f0 + per_word, _NUM_FIELDS), device=device)
        table = (fields[:, f] << ((f - f0) * width)).sum(-1)  # [16 * 64]
        word = torch.zeros(size, dtype=torch.int64, device=device).index_add_(
            0, group, torch.index_select(table, 0, code)
        )
        counts += [(word >> ((j - f0) * width)) & mask for j in f.tolist()]
    multiple = (counts[_F_LANE_ANY] > 1) & (counts[_F_LANE_ALL] == 0)
    covered = counts[_F_CORNER0] > 0
    for c in range(1, 4):
        covered = covered & (counts[_F_CORNER0 + c] > 0)
    non_drivable = ~covered
    oncoming = counts[_F_ROUTE_CENTER] == 0
    center_inter = counts[_F_INTER_CENTER] > 0
    rear_inter = counts[_F_INTER_REAR] > 0
    multiple, non_drivable, oncoming, center_inter, rear_inter = (
        x.reshape(n, T) for x in (multiple, non_drivable, oncoming, center_inter, rear_inter)
    )
    return torch.stack([multiple, non_drivable, oncoming], -1), center_inter, rear_inter

"""The world's camera: `scenes.synthetic.render`'s pinhole camera, batched in torch for many rows at once.

It draws what the synthetic renderer draws (same camera, palette, lane markings, box shading; RGB and
metric z-depth), with two structures precomputed per scenario so that a frame costs a few gathers:

* the ground's class (grass, car park, asphalt) as a raster in the road frame at 0.1 m, stored sparsely:
  1.6 m blocks that one class covers keep just that class, the others their 16 x 16 texels (drawn with
  Pillow's polygon fill). Classification is exact up to a texel (edges within 5 cm);
* the lane-marking pieces near every 2 m cell of the road (`scenes.synthetic.render.marking_pieces`), so
  each nearby road point measures its exact distance to the few pieces that can reach it.

Agent boxes are ray-cast exactly: the camera looks level, so a pixel's ray splits into the image column's
ground-plane ray (a 2-D slab test per column and box) and the row's height (a 1-D slab per row and box),
combined per pixel. Lighting, colours and depth follow the synthetic renderer; frames differ from it only
where a ground class edge crosses a texel (`benchmarks/results/closed_loop.md` measures how much).

Example:
    >>> import torch
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> from explorevla_rl.sim.render import Renderer
    >>> sc = build_scenario(seed=0, road_type="straight", duration_s=1.0)
    >>> renderer = Renderer([sc], image_hw=(16, 28))
    >>> pose = torch.tensor(sc.agent_pose[:, 0]).unsqueeze(0)
    >>> rgb, depth = renderer.render(torch.tensor([0]), torch.tensor(sc.ego_pose[-1:]), pose,
    ...                              torch.tensor(sc.agent_present[:, 0]).unsqueeze(0))
    >>> rgb.shape, rgb.dtype, float(depth.max()) <= 100.0
    (torch.Size([1, 3, 16, 28]), torch.uint8, True)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw
from torch import Tensor

from explorevla_rl import schema
from explorevla_rl.scenes.synthetic import render as synthetic
from explorevla_rl.scenes.synthetic.geometry import to_local
from explorevla_rl.sim.scenario import Scenario

__all__ = ["GroundRaster", "MarkingGrid", "Renderer"]

TEXEL_M = 0.1
BLOCK = 16  # texels per block side
TILE = 256  # texels per rasterisation tile side
CELL_M = 2.0  # marking-grid cell
_REACH_M = 0.75  # a marking piece can colour points this far (half its widest drawn width, 70 m away)
_MAX_PIECES = 8  # pieces kept per cell
GRASS, CARPARK, ASPHALT = 0, 1, 2
_ROAD_LAYERS = (schema.MapLayer.ROADBLOCK, schema.MapLayer.INTERSECTION)


class GroundRaster:
    """A scenario's ground classes (`GRASS`, `CARPARK`, `ASPHALT`) in its road frame, block-sparse.

    Shapes:
        origin [2] (road-frame corner of texel (0, 0)); coarse int32 [Hb, Wb] (``-1 - class`` where one class
        covers the block, else the block's row in ``blocks``); blocks uint8 [nb, 16, 16]

    Example:
        >>> import numpy as np
        >>> square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
        >>> raster = GroundRaster.build(road=[square], carpark=[])
        >>> raster.lookup(np.array([[5.0, 5.0], [10.5, 5.0]])).tolist()  # inside, then 5 cm past the edge
        [2, 0]
    """

    def __init__(self, origin: np.ndarray, coarse: np.ndarray, blocks: np.ndarray) -> None:
        self.origin, self.coarse, self.blocks = origin, coarse, blocks

    @classmethod
    def build(cls, *, road: list[np.ndarray], carpark: list[np.ndarray]) -> GroundRaster:
        """From road-frame rings (asphalt wins over car park where both cover a point)."""
        rings = [(ring, CARPARK) for ring in carpark] + [(ring, ASPHALT) for ring in road]
        if not rings:
            return cls(
                np.zeros(2),
                np.full((1, 1), -1 - GRASS, dtype=np.int32),
                np.zeros((0, BLOCK, BLOCK), np.uint8),
            )
        lo = np.min([r.min(0) for r, _ in rings], axis=0) - 1.0
        hi = np.max([r.max(0) for r, _ in rings], axis=0) + 1.0
        tile_m = TILE * TEXEL_M
        origin = np.floor(lo / tile_m) * tile_m
        n_tiles = np.ceil((hi - origin) / tile_m).astype(int)  # (x, y)
        per_tile = TILE // BLOCK
        coarse = np.full((n_tiles[1] * per_tile, n_tiles[0] * per_tile), -1 - GRASS, dtype=np.int32)
        boxes = np.array([np.concatenate([r.min(0), r.max(0)]) for r, _ in rings])  # [R, 4]
        blocks: list[np.ndarray] = []
        for ty in range(n_tiles[1]):
            for tx in range(n_tiles[0]):
                t0 = origin + np.array([tx, ty]) * tile_m
                hit = (
                    (boxes[:, 0] <= t0[0] + tile_m)
                    & (boxes[:, 2] >= t0[0])
                    & (boxes[:, 1] <= t0[1] + tile_m)
                    & (boxes[:, 3] >= t0[1])
                ).nonzero()[0]
                if len(hit) == 0:
                    continue
                image = Image.new("L", (TILE, TILE), GRASS)
                draw = ImageDraw.Draw(image)
                for i in hit:  # texel (row j, column i) centre at t0 + ((i, j) + 0.5) * texel
                    ring, value = rings[i]
                    px = (ring - t0) / TEXEL_M - 0.5
                    draw.polygon([tuple(p) for p in px.tolist()], fill=value)
                texels = np.asarray(image).reshape(per_tile, BLOCK, per_tile, BLOCK).transpose(0, 2, 1, 3)
                low, high = texels.min((2, 3)), texels.max((2, 3))
                uniform = low == high
                rows = slice(ty * per_tile, (ty + 1) * per_tile)
                cols = slice(tx * per_tile, (tx + 1) * per_tile)
                cell = np.where(uniform, -1 - low.astype(np.int32), 0)
                mixed = np.argwhere(~uniform)
                cell[~uniform] = len(blocks) + np.arange(len(mixed))
                blocks.extend(texels[i, j] for i, j in mixed)
                coarse[rows, cols] = cell
        stacked = np.stack(blocks) if blocks else np.zeros((0, BLOCK, BLOCK), np.uint8)
        return cls(origin, coarse, stacked)

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Classes of road-frame points ``[..., 2]`` (numpy; the renderer's torch lookup does the same)."""
        texel = np.floor((xy - self.origin) / TEXEL_M).astype(np.int64)
        bx, by = texel[..., 0] // BLOCK, texel[..., 1] // BLOCK
        inside = (bx >= 0) & (by >= 0) & (bx < self.coarse.shape[1]) & (by < self.coarse.shape[0])
        c = np.where(
            inside,
            self.coarse[by.clip(0, self.coarse.shape[0] - 1), bx.clip(0, self.coarse.shape[1] - 1)],
            -1 - GRASS,
        )
        fine = (
            self.blocks[c.clip(min=0), texel[..., 1] % BLOCK, texel[..., 0] % BLOCK]
            if len(self.blocks)
            else 0
        )
        return np.where(c < 0, -1 - c, fine)


class MarkingGrid:
    """A scenario's lane-marking pieces (road frame) and, per 2 m cell, the pieces that can reach it.

    Shapes:
        segments [P, 2, 2], dashed bool [P], along [P]; origin [2]; cell int32 [Hc, Wc] (row in ``slots``,
        -1: none near); slots int32 [n, 8] (piece indices, -1 pad)

    Example:
        >>> import numpy as np
        >>> lanes = [np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 3.0], [0.0, 3.0]])]
        >>> grid = MarkingGrid.build(lanes, lanes)
        >>> len(grid.segments) > 0, grid.slots.shape[1]
        (True, 8)
    """

    def __init__(
        self,
        segments: np.ndarray,
        dashed: np.ndarray,
        along: np.ndarray,
        origin: np.ndarray,
        cell: np.ndarray,
        slots: np.ndarray,
    ) -> None:
        self.segments, self.dashed, self.along = segments, dashed, along
        self.origin, self.cell, self.slots = origin, cell, slots

    @classmethod
    def build(cls, lanes: list[np.ndarray], drivable: list[np.ndarray]) -> MarkingGrid:
        seg, dashed, along = synthetic.marking_pieces(lanes, drivable)
        if len(seg) == 0:
            return cls(
                np.zeros((1, 2, 2)),
                np.zeros(1, bool),
                np.zeros(1),
                np.zeros(2),
                np.full((1, 1), -1, np.int32),
                np.full((1, _MAX_PIECES), -1, np.int32),
            )
        lo = seg.reshape(-1, 2).min(0) - 2 * CELL_M
        hi = seg.reshape(-1, 2).max(0) + 2 * CELL_M
        origin = np.floor(lo / CELL_M) * CELL_M
        shape = np.ceil((hi - origin) / CELL_M).astype(int)  # (x, y)
        p_lo = np.floor((seg.min(1) - _REACH_M - origin) / CELL_M).astype(int)  # [P, 2]
        p_hi = np.floor((seg.max(1) + _REACH_M - origin) / CELL_M).astype(int)
        span = int((p_hi - p_lo).max()) + 1
        off = np.stack(np.meshgrid(np.arange(span), np.arange(span), indexing="xy"), -1).reshape(-1, 2)
        cells = p_lo[:, None, :] + off[None]  # [P, span^2, 2]
        ok = (cells <= p_hi[:, None, :]).all(-1)
        # keep cells whose centre is within reach + half a diagonal of the piece
        centre = origin + (cells + 0.5) * CELL_M
        a, b = seg[:, None, 0], seg[:, None, 1]
        d = b - a
        t = np.clip(((centre - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
        dist = np.linalg.norm(centre - (a + t[..., None] * d), axis=-1)
        ok &= dist <= _REACH_M + CELL_M * math.sqrt(0.5)
        piece, which = np.nonzero(ok)
        flat = cells[piece, which, 1] * shape[0] + cells[piece, which, 0]
        order = np.lexsort((dist[piece, which], flat))
        flat, piece = flat[order], piece[order]
        used, start = np.unique(flat, return_index=True)
        rank = np.arange(len(flat)) - np.repeat(start, np.diff(np.append(start, len(flat))))
        keep = rank < _MAX_PIECES
        slots = np.full((len(used), _MAX_PIECES), -1, np.int32)
        slot_of = np.searchsorted(used, flat[keep])
        slots[slot_of, rank[keep]] = piece[keep]
        cell = np.full(shape[::-1], -1, np.int32)
        cell.reshape(-1)[used] = np.arange(len(used))
        return cls(seg, dashed, along, origin, cell, slots)


def _cat_offsets(parts: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    sizes = np.array([p.shape[0] for p in parts], dtype=np.int64)
    return np.concatenate(parts), np.concatenate([[0], np.cumsum(sizes)[:-1]])


class Renderer:
    """Front-camera RGB and depth of many rows at once (torch, on the scenarios' device).

    Args:
        scenarios: the scenarios rows refer to by index.
        image_hw: image height and width.
        device: where frames are drawn.

    Shapes:
        `render`: scenario int64 [n], ego_pose [n, 3] (global rear axle), agent_pose [n, A, 3] (global box
        centres, A >= the scenarios' agents; extra ones must not be present), agent_present bool [n, A]
        -> rgb uint8 [n, 3, H, W], depth_m float32 [n, H, W]

    Example:
        >>> from explorevla_rl.sim.builder import build_scenario
        >>> Renderer([build_scenario(seed=3, road_type="merge", duration_s=1.0)], image_hw=(8, 14)).image_hw
        (8, 14)
    """

    def __init__(
        self,
        scenarios: Sequence[Scenario],
        *,
        image_hw: tuple[int, int],
        device: torch.device | str | None = None,
    ) -> None:
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        dev, f64 = self.device, torch.float64
        H, W = self.image_hw
        rays = synthetic.camera_rays(self.image_hw)  # [P, 3] ego frame, x component 1
        elev = np.clip(rays[:, 2] / np.hypot(rays[:, 0], rays[:, 1]), 0.0, 0.6) / 0.6
        sky = synthetic.SKY_HORIZON[None] * (1 - elev[:, None]) + synthetic.SKY_TOP[None] * elev[:, None]
        self._sky = torch.tensor(sky, dtype=torch.float32, device=dev)  # [P, 3]
        ground = rays[:, 2] < -1e-6
        t = np.where(ground, -synthetic.CAMERA_Z_M / np.where(ground, rays[:, 2], -1.0), np.inf)
        ground &= t < synthetic.MAX_DEPTH_M * 1.5
        gi = np.nonzero(ground)[0]
        self._ground_index = torch.tensor(gi, device=dev)
        gp = np.array([synthetic.CAMERA_X_M, 0.0])[None] + t[gi, None] * rays[gi, :2]
        self._ground_xy = torch.tensor(gp, dtype=f64, device=dev)  # [G, 2] ego frame
        self._ground_t = torch.tensor(t[gi], dtype=f64, device=dev)
        near = np.nonzero(t[gi] < synthetic.MARKING_RANGE_M)[0]
        self._near = torch.tensor(near, device=dev)
        footprint = t[gi][near] / synthetic.camera_intrinsics(self.image_hw)[0, 0] * 1.5
        half = np.maximum(synthetic.MARKING_HALF_WIDTH_M, footprint / 2)
        self._mark_half = torch.tensor(half, dtype=torch.float32, device=dev)  # [Gn]
        self._mark_strength = torch.tensor(
            np.clip(synthetic.MARKING_HALF_WIDTH_M / half, 0.0, 1.0), dtype=torch.float32, device=dev
        )
        self._ray_y = torch.tensor(rays.reshape(H, W, 3)[0, :, 1], dtype=torch.float32, device=dev)  # [W]
        self._ray_z = torch.tensor(rays.reshape(H, W, 3)[:, 0, 2], dtype=torch.float32, device=dev)  # [H]
        self._palette = {
            k: torch.tensor(v, dtype=torch.float32, device=dev)
            for k, v in (
                ("grass", synthetic.GRASS),
                ("carpark", synthetic.CARPARK),
                ("asphalt", synthetic.ASPHALT),
                ("marking", synthetic.MARKING),
            )
        }
        colours = [synthetic.CLASS_COLOUR[schema.AgentClass(c)] for c in range(len(schema.AgentClass))]
        self._class_colour = torch.tensor(colours, dtype=torch.float32, device=dev)  # [classes, 3]
        self._light = torch.tensor(synthetic.LIGHT_DIR, dtype=torch.float32, device=dev)
        self._build_maps(scenarios)

    def _build_maps(self, scenarios: Sequence[Scenario]) -> None:
        dev, f64 = self.device, torch.float64
        rasters, grids = [], []
        for sc in scenarios:
            maps = sc.info.get("_render_maps")
            if maps is None:
                maps = _scenario_maps(sc)
                sc.info["_render_maps"] = maps
            rasters.append(maps[0])
            grids.append(maps[1])
        self._placement = torch.tensor(np.stack([sc.placement for sc in scenarios]), dtype=f64, device=dev)
        self._agent_size = [
            torch.tensor(sc.agent_size_m, dtype=torch.float32, device=dev) for sc in scenarios
        ]
        self._agent_class = [torch.tensor(sc.agent_class, device=dev) for sc in scenarios]
        # ground rasters, flattened
        coarse, coarse_off = _cat_offsets([r.coarse.reshape(-1) for r in rasters])
        blocks, block_off = _cat_offsets([r.blocks for r in rasters])
        self._coarse = torch.tensor(coarse, device=dev)
        self._coarse_off = torch.tensor(coarse_off, device=dev)
        self._coarse_shape = torch.tensor(
            [r.coarse.shape for r in rasters], device=dev
        )  # [S, 2] (rows, cols)
        self._raster_origin = torch.tensor(
            np.stack([r.origin for r in rasters]), dtype=torch.float32, device=dev
        )
        self._blocks = torch.tensor(
            blocks if len(blocks) else np.zeros((1, BLOCK, BLOCK), np.uint8), device=dev
        )
        self._block_off = torch.tensor(block_off, device=dev)
        # marking grids, flattened
        seg, seg_off = _cat_offsets([g.segments for g in grids])
        f32 = torch.float32  # road-frame coordinates are within a few km: float32 is exact to a millimetre
        seg_t = torch.tensor(seg, dtype=f32, device=dev)  # [P, 2, 2]: separate contiguous columns are faster
        self._seg_a = (seg_t[:, 0, 0].contiguous(), seg_t[:, 0, 1].contiguous())
        self._seg_d = tuple((seg_t[:, 1, i] - seg_t[:, 0, i]).contiguous() for i in (0, 1))
        len2 = (self._seg_d[0] * self._seg_d[0] + self._seg_d[1] * self._seg_d[1]).clamp(min=1e-12)
        self._seg_len2, self._seg_len = len2, torch.sqrt(len2)
        self._dashed = torch.tensor(np.concatenate([g.dashed for g in grids]), device=dev)
        self._along = torch.tensor(np.concatenate([g.along for g in grids]), dtype=f32, device=dev)
        cell, cell_off = _cat_offsets([g.cell.reshape(-1) for g in grids])
        slots, slot_off = _cat_offsets([g.slots for g in grids])
        self._cell = torch.tensor(cell, device=dev)
        self._cell_off = torch.tensor(cell_off, device=dev)
        self._cell_shape = torch.tensor([g.cell.shape for g in grids], device=dev)
        self._grid_origin = torch.tensor(np.stack([g.origin for g in grids]), dtype=f32, device=dev)
        self._slots = torch.tensor(slots, device=dev)
        self._slot_off = torch.tensor(slot_off, device=dev)
        self._seg_off = torch.tensor(seg_off, device=dev)

    # ----------------------------------------------------------------------------------------------
    def _ground_class(self, scn: Tensor, road_xy: Tensor) -> Tensor:
        """Classes of road-frame points ``[n, G, 2]`` -> int64 [n, G] (`GroundRaster.lookup` in torch)."""
        texel = torch.floor((road_xy - self._raster_origin[scn][:, None]) / TEXEL_M).to(torch.int64)
        bx, by = (
            texel[..., 0].div(BLOCK, rounding_mode="floor"),
            texel[..., 1].div(BLOCK, rounding_mode="floor"),
        )
        rows, cols = self._coarse_shape[scn, 0][:, None], self._coarse_shape[scn, 1][:, None]
        inside = (bx >= 0) & (by >= 0) & (bx < cols) & (by < rows)
        flat = self._coarse_off[scn][:, None] + by.clamp(min=0) * cols + bx.clamp(min=0)
        c = torch.where(
            inside,
            self._coarse[flat.clamp(max=self._coarse.numel() - 1)],
            torch.full_like(flat, -1 - GRASS, dtype=self._coarse.dtype),
        ).to(torch.int64)
        block = (self._block_off[scn][:, None] + c.clamp(min=0)).clamp(max=self._blocks.shape[0] - 1)
        fine = self._blocks[block, texel[..., 1] % BLOCK, texel[..., 0] % BLOCK].to(torch.int64)
        return torch.where(c < 0, -1 - c, fine)

    def _markings(self, scn: Tensor, road_xy: Tensor, on_road: Tensor) -> Tensor:
        """Marking strength in [0, 1] of road-frame points ``[n, Gn, 2]`` (the `_near` ground points);
        only points on the road with a piece near their cell are measured (sparse pairs)."""
        n, Gn = on_road.shape
        out = torch.zeros(n * Gn, dtype=torch.float32, device=self.device)
        cell = torch.floor((road_xy - self._grid_origin[scn][:, None]) / CELL_M).to(torch.int64)
        rows, cols = self._cell_shape[scn, 0][:, None], self._cell_shape[scn, 1][:, None]
        inside = (cell[..., 0] >= 0) & (cell[..., 1] >= 0) & (cell[..., 0] < cols) & (cell[..., 1] < rows)
        flat = self._cell_off[scn][:, None] + cell[..., 1].clamp(min=0) * cols + cell[..., 0].clamp(min=0)
        slot = torch.where(
            inside & on_road,
            self._cell[flat.clamp(max=self._cell.numel() - 1)].to(torch.int64),
            torch.full_like(flat, -1),
        )
        q = (slot >= 0).reshape(-1).nonzero().flatten()  # measured points, flat over [n, Gn]
        if q.numel() == 0:
            return out.reshape(n, Gn)
        row = q.div(Gn, rounding_mode="floor")
        cand = self._slots[self._slot_off[scn][row] + slot.reshape(-1)[q]].to(torch.int64)  # [Q, K]
        qi, k = (cand >= 0).nonzero(as_tuple=True)  # (point, piece) pairs
        piece = self._seg_off[scn][row[qi]] + cand[qi, k]  # [R]
        point = q[qi]
        rx = road_xy[..., 0].reshape(-1)[point] - self._seg_a[0][piece]
        ry = road_xy[..., 1].reshape(-1)[point] - self._seg_a[1][piece]
        dx, dy = self._seg_d[0][piece], self._seg_d[1][piece]
        tt = ((rx * dx + ry * dy) / self._seg_len2[piece]).clamp(0.0, 1.0)
        ex, ey = rx - tt * dx, ry - tt * dy
        dist = torch.sqrt(ex * ex + ey * ey)
        along = self._along[piece] + tt * self._seg_len[piece]
        on_dash = ~self._dashed[piece] | (torch.floor(along / synthetic.DASH_M) % 3 == 0)
        g = q[qi] % Gn
        value = torch.where(
            (dist < self._mark_half[g]) & on_dash, self._mark_strength[g], torch.zeros_like(dist)
        )
        return out.scatter_reduce(0, q[qi], value, reduce="amax").reshape(n, Gn)

    def _agents(
        self, scn: Tensor, ego: Tensor, agent_pose: Tensor, agent_present: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Nearest agent-box hit per pixel: depth [n, H, W] (inf: none) and colour [n, H, W, 3]."""
        n, A = agent_present.shape
        H, W = self.image_hw
        dev = self.device
        size = torch.zeros(n, A, 3, dtype=torch.float32, device=dev)
        cls = torch.zeros(n, A, dtype=torch.int64, device=dev)
        for i, s in enumerate(scn.tolist()):
            k = self._agent_size[s].shape[0]
            size[i, :k], cls[i, :k] = self._agent_size[s], self._agent_class[s].clamp(min=0)
        # boxes in the camera's ground frame (ego frame shifted to the camera), culled
        c, s = torch.cos(ego[:, 2:3]), torch.sin(ego[:, 2:3])
        dx = agent_pose[..., 0] - ego[:, 0:1]
        dy = agent_pose[..., 1] - ego[:, 1:2]
        bx = (c * dx + s * dy - synthetic.CAMERA_X_M).float()  # [n, A] box centre relative to the camera
        by = (-s * dx + c * dy).float()
        yaw = (agent_pose[..., 2] - ego[:, 2:3]).float()
        reach = torch.linalg.vector_norm(size[..., :2], dim=-1) / 2
        # only boxes whose bounding circle reaches the camera's horizontal field of view (a wedge)
        half_fov = math.radians(synthetic.HFOV_DEG) / 2
        in_fov = by.abs() <= bx * math.tan(half_fov) + reach / math.cos(half_fov)
        keep = agent_present & (bx + reach > 0.05) & (bx - reach < synthetic.MAX_DEPTH_M * 1.5) & in_fov
        A_vis = int(keep.sum(-1).max()) if keep.numel() else 0
        if A_vis == 0:
            return (torch.full((n, H, W), math.inf, device=dev), torch.zeros(n, H, W, 3, device=dev))
        order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)[:, :A_vis]  # visible first

        def take(x: Tensor) -> Tensor:
            return torch.gather(x, 1, order if x.ndim == 2 else order[..., None].expand(-1, -1, x.shape[-1]))

        bx, by, yaw, size, cls, keep = take(bx), take(by), take(yaw), take(size), take(cls), take(keep)
        cy_, sy_ = torch.cos(yaw), torch.sin(yaw)  # [n, A]
        # the column rays (1, ray_y) in each box frame; the origin is the camera
        ox = cy_ * (-bx) + sy_ * (-by)
        oy = -sy_ * (-bx) + cy_ * (-by)
        ry = self._ray_y[None, None, :]  # [1, 1, W]
        dxb = cy_[..., None] + sy_[..., None] * ry  # [n, A, W]
        dyb = -sy_[..., None] + cy_[..., None] * ry
        hl, hw, hh = size[..., 0:1] / 2, size[..., 1:2] / 2, size[..., 2:3]
        tx1, tx2 = (-hl - ox[..., None]) / _nonzero(dxb), (hl - ox[..., None]) / _nonzero(dxb)
        ty1, ty2 = (-hw - oy[..., None]) / _nonzero(dyb), (hw - oy[..., None]) / _nonzero(dyb)
        txn, txf = torch.minimum(tx1, tx2), torch.maximum(tx1, tx2)
        tyn, tyf = torch.minimum(ty1, ty2), torch.maximum(ty1, ty2)
        rz = _nonzero(self._ray_z)[None, None, :]  # [1, 1, H]
        tz1, tz2 = (0.0 - synthetic.CAMERA_Z_M) / rz, (hh - synthetic.CAMERA_Z_M) / rz
        tzn, tzf = torch.minimum(tz1, tz2), torch.maximum(tz1, tz2)  # [n, A, H]
        # the entry face: a side (x or y of the box, per column) or the top (per row); culled boxes: at inf
        x_face = txn >= tyn
        t_xy_near = torch.where(keep[..., None], torch.maximum(txn, tyn), math.inf)
        t_near = torch.maximum(t_xy_near[:, :, None, :], tzn[..., None])  # [n, A, H, W]
        t_far = torch.minimum(torch.minimum(txf, tyf)[:, :, None, :], tzf[..., None])
        t_hit = torch.where((t_near <= t_far) & (t_near > 0.05), t_near, math.inf)
        depth, best = t_hit.min(1)  # [n, H, W]
        # Lambert shading of the side faces per column (the face normal in the ego frame), then per pixel
        zero = torch.zeros_like(dxb)
        nlx = torch.where(x_face, -torch.sign(dxb), zero)
        nly = torch.where(x_face, zero, -torch.sign(dyb))
        c3, s3 = cy_[..., None], sy_[..., None]
        side = (c3 * nlx - s3 * nly) * self._light[0] + (s3 * nlx + c3 * nly) * self._light[1]  # [n, A, W]
        flat = best.reshape(n, H * W)
        pixel = torch.arange(H * W, device=dev)
        col, row = pixel % W, pixel.div(W, rounding_mode="floor")
        at_col = flat * W + col  # [n, H W] into [n, A W]
        top = tzn.reshape(n, -1).gather(1, flat * H + row) > t_xy_near.reshape(n, -1).gather(1, at_col)
        lam = torch.where(top, self._light[2], side.reshape(n, -1).gather(1, at_col)).clamp(0.0, 1.0)
        base = self._class_colour[cls.gather(1, flat)]  # [n, H W, 3]
        return depth, (base * (0.45 + 0.55 * lam)[..., None]).reshape(n, H, W, 3)

    @torch.no_grad()
    def render(
        self, scenario: Tensor, ego_pose: Tensor, agent_pose: Tensor, agent_present: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Draw rows of scenarios ``scenario`` from ``ego_pose`` with their agents (the class docstring)."""
        H, W = self.image_hw
        n = scenario.shape[0]
        dev, f64 = self.device, torch.float64
        scn = scenario.to(dev)
        ego = ego_pose.to(dev, f64)
        rgb = self._sky[None].expand(n, -1, -1).clone()  # [n, P, 3]
        depth = torch.full((n, H * W), synthetic.MAX_DEPTH_M, dtype=torch.float32, device=dev)
        # ground: the pixels' fixed ground points, placed at each ego pose
        c, s = torch.cos(ego[:, 2:3]), torch.sin(ego[:, 2:3])
        gx, gy = self._ground_xy[None, :, 0], self._ground_xy[None, :, 1]
        world = torch.stack([ego[:, 0:1] + c * gx - s * gy, ego[:, 1:2] + s * gx + c * gy], -1)  # [n, G, 2]
        checker = (
            torch.floor(world[..., 0] / synthetic.CHECKER_M)
            + torch.floor(world[..., 1] / synthetic.CHECKER_M)
        ) % 2
        colour = self._palette["grass"] * (0.92 + 0.08 * checker.float())[..., None]
        g = self._placement[scn]
        gc, gs = torch.cos(g[:, 2:3]), torch.sin(g[:, 2:3])
        wx, wy = world[..., 0] - g[:, 0:1], world[..., 1] - g[:, 1:2]
        road_xy = torch.stack([gc * wx + gs * wy, -gs * wx + gc * wy], -1).float()  # [n, G, 2] road frame
        cls = self._ground_class(scn, road_xy)
        colour = torch.where((cls == CARPARK)[..., None], self._palette["carpark"], colour)
        on_road = cls == ASPHALT
        colour = torch.where(on_road[..., None], self._palette["asphalt"], colour)
        near = self._near
        strength = self._markings(scn, road_xy[:, near], on_road[:, near])
        colour[:, near] = (
            colour[:, near] * (1 - strength[..., None]) + self._palette["marking"] * strength[..., None]
        )
        rgb[:, self._ground_index] = colour
        depth[:, self._ground_index] = self._ground_t.clamp(max=synthetic.MAX_DEPTH_M).float()[None]
        # agent boxes in front of the ground or sky
        box_depth, box_colour = self._agents(scn, ego, agent_pose.to(dev, f64), agent_present.to(dev))
        box_depth = box_depth.reshape(n, H * W)
        front = box_depth < depth
        rgb = torch.where(front[..., None], box_colour.reshape(n, H * W, 3), rgb)
        depth = torch.where(front, box_depth, depth)
        image = rgb.round().clamp(0, 255).to(torch.uint8).reshape(n, H, W, 3).permute(0, 3, 1, 2).contiguous()
        return image, depth.reshape(n, H, W)


def _nonzero(v: Tensor) -> Tensor:
    """``v`` with values closer to 0 than 1e-12 replaced by 1e-12 (a safe divisor for the slab tests)."""
    return torch.where(v.abs() < 1e-12, torch.full_like(v, 1e-12), v)


def _scenario_maps(sc: Scenario) -> tuple[GroundRaster, MarkingGrid]:
    """The raster and marking grid of a scenario's map, in its road frame."""
    g = sc.placement
    rings = {int(m): [] for m in schema.MapLayer}
    for ring, layer in zip(sc.polygons, sc.polygon_layer.tolist()):
        rings[layer].append(to_local(g, ring))
    road = rings[schema.MapLayer.ROADBLOCK] + rings[schema.MapLayer.INTERSECTION]
    carpark = rings[schema.MapLayer.CARPARK_AREA]
    return (
        GroundRaster.build(road=road, carpark=carpark),
        MarkingGrid.build(rings[schema.MapLayer.LANE], road + carpark),
    )

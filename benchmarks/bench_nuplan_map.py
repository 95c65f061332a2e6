"""nuPlan map reader speed on a city-size synthetic GeoPackage, measured side by side in one run.

The map is a grid of one-way, two-lane roads between signal-free intersections (every turn but the U-turn
has a roadblock connector with two lane connectors), stored in WGS84 like the real files: with the default
``--grid 40`` it holds about 155 000 features, the size of a real nuPlan city map.

Measurements:

* ``open``: `NuPlanMap.open` plus the first ``scene_map`` (reads, reprojects and indexes every layer);
* ``scene_map``: one scene's excerpt (route correction, 100 m drivable map, starting lane, centerline) on a
  warm map, for random start poses and 20-block routes that list only the roadblocks (so every gap is filled
  by a search);
* ``box query``: the 100 m box query of the excerpt through the layer's STRtree, against the full scan
  (``shapely.intersects`` over every geometry of the layer) it replaces;
* ``gap search``: the route-gap breadth-first search (`nuplan_route.bfs_blocks`) against the literal NAVSIM
  search (no visited set) over growing gaps.

Usage:
    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/bench_nuplan_map.py [--grid 40] [--scenes 200]
        [--markdown benchmarks/results/nuplan_map.md]
"""

from __future__ import annotations

import argparse
import datetime
import functools
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import pyogrio
import pyogrio.raw
import shapely
import shapely.affinity

from explorevla_rl.convert import nuplan_route
from explorevla_rl.convert.nuplan_map import MAP_VERSION, NuPlanMap
from tests.convert.fixtures_map import HALF_NODE_M, OX, OY, grid_city_layers, literal_bfs


def _write_map(root: Path, n: int) -> tuple[Path, int]:
    """A maps root with the grid city as ``us-nv-las-vegas-strip`` (stored in EPSG:4326); feature count."""
    from explorevla_rl.convert.nuplan_map import _column

    path = root / "us-nv-las-vegas-strip" / "1.0" / "map.gpkg"
    path.parent.mkdir(parents=True)
    (root / f"{MAP_VERSION}.json").write_text('{"us-nv-las-vegas-strip": {"version": "1.0"}}')
    utm = root / "utm.gpkg"
    pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": "OFF"})
    total = 0
    for name, (kind, names, rows) in grid_city_layers(n).items():
        geoms = [shapely.affinity.translate(r[0], OX, OY) for r in rows]
        wkb = shapely.to_wkb(np.array(geoms, dtype=object)) if rows else np.empty(0, object)
        values, masks = zip(*(_column([r[1 + k] for r in rows]) for k in range(len(names))))
        pyogrio.raw.write(utm, wkb, [values[0]], ["fid"], layer=name, driver="GPKG", geometry_type=kind,
                          crs="EPSG:32611")
        _, fids, projected, _ = pyogrio.raw.read(
            utm, sql=f'SELECT fid, ST_Transform(geom, 4326) AS geom FROM "{name}"', return_fids=True)
        by_fid = dict(zip(fids.tolist(), projected if projected is not None else []))
        wkb = np.array([by_fid[f] for f in values[0].tolist()], dtype=object)
        pyogrio.raw.write(path, wkb, list(values), list(names), field_mask=list(masks), layer=name,
                          driver="GPKG", geometry_type=kind, crs="EPSG:4326")
        total += len(rows)
    pyogrio.raw.write(path, None, [np.array(["projectedCoordSystem"], dtype=object),
                                   np.array(["epsg:32611"], dtype=object)], ["key", "value"], layer="meta",
                      driver="GPKG")
    return root, total


def _timed(fn, repeats: int) -> tuple[float, float, object]:
    """(median wall ms, median CPU ms, last result) of ``fn()``."""
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu), out


def _random_scene(m: NuPlanMap, rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
    """A rear-axle pose on a random lane and a route of up to 20 roadblocks from its roadblock (a random
    walk that never crosses an intersection twice), listing roadblocks only."""
    blocks = m.table("lane_groups_polygons").fids
    block = m.block(str(int(rng.choice(blocks))))
    route, crossed = [block.id], []
    while len(route) < 20:
        options = [c for c in m.block(route[-1]).outgoing_ids
                   if not any(m.block(c).polygon.intersects(p) for p in crossed)]
        if not options:
            break
        connector = m.block(str(rng.choice(options)))
        crossed.append(connector.polygon.buffer(HALF_NODE_M))
        route.append(connector.outgoing_ids[0])
    path = m.edge(block.edge_ids[int(rng.integers(len(block.edge_ids)))]).discrete_path
    k = int(rng.integers(len(path) - 1))
    pose = path[k].copy()
    pose[:2] += rng.uniform(0, 1) * (path[k + 1, :2] - path[k, :2])
    return pose, route


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", type=int, default=40, help="intersections per side")
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--markdown", type=Path, default=None, help="append the results table to this file")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        root, features = _write_map(Path(tmp), args.grid)
        lines.append(f"map: {args.grid} x {args.grid} grid, {features} features, written in "
                     f"{time.perf_counter() - t0:.1f} s")
        t0, c0 = time.perf_counter(), time.process_time()
        m = NuPlanMap.open(root, "us-nv-las-vegas-strip")
        pose, route = _random_scene(m, rng)
        m.scene_map(ego_pose=pose, route_roadblock_ids=route)
        lines.append(f"| open + first scene_map (read, reproject, index every layer) | "
                     f"{1e3 * (time.perf_counter() - t0):.0f} | {1e3 * (time.process_time() - c0):.0f} |")
        scenes = [_random_scene(m, rng) for _ in range(args.scenes)]
        it = iter(scenes * 2)

        def one():
            p, r = next(it)
            return m.scene_map(ego_pose=p, route_roadblock_ids=r)

        wall, cpu, sm = _timed(one, args.scenes)
        lines.append(f"| scene_map, warm map (routes of up to 20 roadblocks, connectors left out; "
                     f"{len(sm.polygon_xy)} polygons, {len(sm.centerline)} centerline points in the last) | "
                     f"{wall:.2f} | {cpu:.2f} |")
        table = m.table("lane_groups_polygons")
        x, y = scenes[0][0][:2]
        box = shapely.box(x - 100, y - 100, x + 100, y + 100)
        w_tree, c_tree, _ = _timed(lambda: np.sort(table.tree.query(box, predicate="intersects")), 200)
        w_scan, c_scan, _ = _timed(lambda: np.flatnonzero(shapely.intersects(table.geometry, box)), 50)
        lines.append(f"| 100 m box query over {len(table.fids)} roadblocks: STRtree | {w_tree:.3f} | "
                     f"{c_tree:.3f} |")
        lines.append(f"| same, full scan (`shapely.intersects` over the layer) | {w_scan:.3f} | "
                     f"{c_scan:.3f} |")
        lines.append(f"| ratio full scan / STRtree (wall) | {w_scan / w_tree:.0f}x | |")
        for gap in (2, 8, 14, 20):  # route[i] -> route[i + 1] with `gap` blocks between them
            start = scenes[0][1][0]
            targets = [start]
            for _ in range(gap):
                targets = [b for t in targets for b in m.block(t).outgoing_ids]
            target = targets[-1]
            w_new, c_new, a = _timed(functools.partial(nuplan_route.bfs_blocks, m, start, [target],
                                                       max_depth=30), 20)
            w_lit, c_lit, b = _timed(functools.partial(literal_bfs, m, start, [target], 30), 3)
            same = "same path" if a == b else "PATHS DIFFER"
            lines.append(f"| gap search over {gap} blocks: bfs_blocks / literal NAVSIM search ({same}) | "
                         f"{w_new:.2f} / {w_lit:.2f} | {c_new:.2f} / {c_lit:.2f} (CPU ratio "
                         f"{c_lit / c_new:.1f}x) |")
    head = [
        f"- Date: {datetime.date.today()}. Machine: 2-core x86_64 CPU, no GPU ({platform.machine()}), shared "
        "with other jobs; CPU time beside wall time.",
        f"- Command: `PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/bench_nuplan_map.py "
        f"--grid {args.grid} --scenes {args.scenes}`",
        "",
        "| measurement | wall ms (median) | CPU ms (median) |",
        "|---|---|---|",
    ]
    text = "\n".join([lines[0], "", *head, *lines[1:]])
    print(text)
    if args.markdown is not None:
        with open(args.markdown, "a") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()

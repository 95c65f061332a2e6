"""A plain loop version of PDM-Closed's proposal unroll on shapely geometry, for checking the batched one.

It follows the structure of NAVSIM's ``PDMGenerator`` as the spec describes it (one scene, path by path,
step by step, proposal by proposal, one mutable lead record per path and step) and uses shapely for every
geometric question (``project``, ``substring``, ``buffer`` with square caps, ``intersects``,
``distance``, ``centroid``) and SciPy's ``interp1d`` for the path interpolation, so it shares no geometry
code with `explorevla_rl.planning`.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from scipy.interpolate import interp1d
from shapely.ops import substring

from explorevla_rl import schema

HALF_WIDTH_M = 1.1485
HALF_LENGTH_M = 2.588
REAR_AXLE_TO_CENTER_M = 1.461
FRONT_LENGTH_M = 4.049
REAR_LENGTH_M = 1.127


def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))


class LoopPath:
    def __init__(self, poses: np.ndarray):
        self.xy = poses[:, :2]
        self.heading = np.unwrap(poses[:, 2])
        self.progress = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.xy, axis=0), axis=-1))])
        self.line = shapely.LineString(self.xy)
        self.length = float(self.progress[-1])
        self._interp = interp1d(self.progress, np.c_[self.xy, self.heading], axis=0)

    def interpolate(self, s: np.ndarray) -> np.ndarray:
        out = self._interp(np.clip(s, 1e-5, self.length))
        out[..., 2] = _wrap(out[..., 2])
        return np.nan_to_num(out, nan=0.0)

    def substring(self, s0: float, s1: float):
        inside = (self.progress >= s0) & (self.progress <= s1)
        if inside.sum() < 2:
            return substring(self.line, s0, s1)
        return shapely.LineString(self.xy[inside])


def _ego_polygon(pose) -> shapely.Polygon:
    x, y, h = pose
    c = np.array([x + REAR_AXLE_TO_CENTER_M * math.cos(h), y + REAR_AXLE_TO_CENTER_M * math.sin(h)])
    return _box(c, h, HALF_LENGTH_M, HALF_WIDTH_M)


def _box(center, heading, half_length, half_width) -> shapely.Polygon:
    f = np.array([math.cos(heading), math.sin(heading)])
    lat = np.array([-math.sin(heading), math.cos(heading)])
    pts = [
        center + a * half_length * f + b * half_width * lat for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))
    ]
    return shapely.Polygon(pts)


def observation(scene):
    """Obstacles of one unbatched scene: token -> (polygon at step k, is_agent, speed, heading)."""
    ego = scene.ego_pose[-1].numpy()
    ego_c = ego[:2] + REAR_AXLE_TO_CENTER_M * np.array([math.cos(ego[2]), math.sin(ego[2])])
    ego_poly = _ego_polygon(ego)
    caps = {
        int(schema.AgentClass.VEHICLE): 50,
        int(schema.AgentClass.PEDESTRIAN): 25,
        int(schema.AgentClass.BICYCLE): 10,
    }
    groups: dict[int, list] = {}
    for a in range(scene.agent_pose.shape[0]):
        if not (bool(scene.agent_present[a, 0]) and bool(scene.agent_valid[a])):
            continue
        pose = scene.agent_pose[a, 0].numpy()
        d = float(np.linalg.norm(pose[:2] - ego_c))
        if d > 100.0:
            continue
        cls = int(scene.agent_class[a])
        groups.setdefault(cls if cls in caps else -1, []).append((d, a))
    kept = []
    for g, items in groups.items():
        items.sort(key=lambda t: t[0])
        kept += [a for _, a in items[: caps.get(g, 50)]]
    objects = {}
    for a in sorted(kept):
        pose = scene.agent_pose[a, 0].numpy()
        vel = scene.agent_velocity_mps[a, 0].numpy()
        size = scene.agent_size_m[a].numpy()
        is_agent = int(scene.agent_class[a]) in [int(c) for c in schema.AGENT_CLASSES]
        speed = float(np.hypot(*vel))
        heading = float(pose[2])
        forward = abs(_wrap(heading - math.atan2(vel[1], vel[0]))) < math.pi / 2
        course = heading if forward else heading + math.pi
        step = speed * np.array([math.cos(course), math.sin(course)]) if is_agent else np.zeros(2)

        def poly_at(k, pose=pose, step=step, size=size, heading=heading):
            return _box(pose[:2] + k * 0.1 * step, heading, size[0] / 2.0, size[1] / 2.0)

        if poly_at(0).intersects(ego_poly):
            continue
        objects[f"agent_{a}"] = (poly_at, is_agent, speed, heading)
    for li in range(scene.light_polygon_index.shape[0]):
        q = int(scene.light_polygon_index[li])
        if not (
            bool(scene.light_valid[li]) and bool(scene.light_red[li, 0]) and bool(scene.polygon_on_route[q])
        ):
            continue
        n = int(scene.polygon_num_vertices[q])
        poly = shapely.Polygon(scene.polygon_xy[q, :n].numpy())
        if ego_poly.within(poly):
            continue
        objects[f"red_light_{li}"] = (lambda k, poly=poly: poly, False, 0.0, 0.0)
    return objects


def unroll(scene, targets_mps: np.ndarray, *, num_steps: int = 40, extend_to: int = 50):
    """Unroll 3 paths x 5 policies for ``num_steps``, then every proposal alone to ``extend_to``.

    Returns progress [15, T], speed [15, T], lead [15, T, 3], pose [15, T, 3] with T = extend_to + 1.
    """
    valid = scene.centerline_valid.numpy()
    center = scene.centerline.numpy()[valid]
    objects = observation(scene)
    ego = scene.ego_pose[-1].numpy()
    v0 = float(scene.ego_velocity_mps[-1, 0])
    T = extend_to + 1
    K = len(targets_mps)
    prog, speed = np.zeros((3 * K, T)), np.zeros((3 * K, T))
    lead, pose = np.zeros((3 * K, T, 3)), np.zeros((3 * K, T, 3))
    for p, offset in enumerate((0.0, -1.0, 1.0)):
        poses = center.copy()
        poses[:, 0] -= offset * np.sin(center[:, 2])
        poses[:, 1] += offset * np.cos(center[:, 2])
        path = LoopPath(poses)
        rows = list(range(p * K, (p + 1) * K))
        s0 = path.line.project(shapely.Point(ego[:2]))
        prog[rows, 0], speed[rows, 0] = s0, v0
        pose[rows, 0] = path.interpolate(np.array([s0]))[0]
        corridor = path.substring(s0, s0 + abs(targets_mps.max()) * 50 * 0.1).buffer(
            HALF_WIDTH_M, cap_style="square"
        )

        def step(i, batch, path=path, corridor=corridor):
            if i % 2:
                lead[batch, i] = lead[batch, i - 1]
            else:
                record = np.zeros(3)
                frame = {t: o[0](i // 2 * 2) for t, o in objects.items()}
                hits = {t: path.line.project(g.centroid) for t, g in frame.items() if g.intersects(corridor)}
                for r in batch:
                    ahead = {t: s for t, s in hits.items() if s > prog[r, i - 1]}
                    if ahead:
                        ego_poly = _ego_polygon(pose[r, i - 1])
                        dists = [ego_poly.distance(frame[t]) for t in ahead]
                        best = list(ahead)[int(np.argmin(dists))]
                        record[0] = prog[r, i - 1] + min(dists)
                        if not best.startswith("red_light"):
                            _, is_agent, v_obj, h_obj = objects[best]
                            record[1] = (
                                v_obj * math.cos(_wrap(h_obj - pose[r, i - 1, 2])) if is_agent else 0.0
                            )
                    else:
                        record[0], record[2] = path.length, HALF_LENGTH_M
                    lead[r, i] = record
            for r in batch:
                v, s = speed[r, i - 1], prog[r, i - 1]
                s_lead, v_lead, rear = lead[r, i]
                target = targets_mps[r % K]
                s_star = 1.0 + v * 1.5 + v * (v - v_lead) / (2.0 * math.sqrt(1.5 * 3.0))
                gap = max(s_lead - s - rear, 1.0)
                a = float(np.clip(1.5 * (1.0 - (v / target) ** 10 - (s_star / gap) ** 2), -3.0, 1.5))
                prog[r, i], speed[r, i] = s + 0.1 * v, v + 0.1 * a
            pose[batch, i] = path.interpolate(prog[batch, i])

        for i in range(1, num_steps + 1):
            step(i, rows)
        for r in rows:
            for i in range(num_steps + 1, extend_to + 1):
                step(i, [r])
    return prog, speed, lead, pose

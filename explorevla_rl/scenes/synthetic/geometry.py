"""Planar geometry of the synthetic world (numpy, float64): paths, SE(2) frames and oriented boxes.

All functions are pure. A `Path` is a polyline with arc length and heading; roads, lanes, the route
centerline and agent paths are all paths.

Example:
    >>> import numpy as np
    >>> from explorevla_rl.scenes.synthetic.geometry import Path, integrate_curvature
    >>> p = integrate_curvature(np.array([0.0, 0.0, 0.0]), lengths_m=[10.0], curvatures=[(0.0, 0.0)])
    >>> round(float(p.length_m), 6), p.interp(np.array([5.0]))[0].round(6).tolist()
    (10.0, [[5.0, 0.0]])
    >>> s, l = p.project(np.array([[3.0, 2.0]]))
    >>> s.round(6).tolist(), l.round(6).tolist()
    ([3.0], [2.0])
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from explorevla_rl.angles import wrap_angle
from explorevla_rl.schema import (
    EGO_FRONT_LENGTH_M,
    EGO_LENGTH_M,
    EGO_REAR_LENGTH_M,
    EGO_WIDTH_M,
)

# nuPlan's Pacifica (`schema`), with the names the synthetic world uses
EGO_HEIGHT_M = 1.777
EGO_FRONT_M = EGO_FRONT_LENGTH_M  # rear axle -> front bumper
EGO_REAR_M = EGO_REAR_LENGTH_M  # rear axle -> rear bumper
REAR_AXLE_TO_CENTER_M = EGO_LENGTH_M / 2 - EGO_REAR_M  # 1.461


@dataclass(frozen=True)
class Path:
    """A polyline with cumulative arc length and per-vertex heading.

    Shapes:
        xy [n, 2]; s [n] (m, from 0); heading [n] (rad, unwrapped)

    Example:
        >>> p = Path.from_xy(np.array([[0.0, 0.0], [3.0, 4.0]]))
        >>> p.length_m, round(float(p.heading[0]), 4)
        (5.0, 0.9273)
    """

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray

    @classmethod
    def from_xy(cls, xy: np.ndarray, heading: np.ndarray | None = None) -> Path:
        """Build from points; headings from finite differences unless given."""
        xy = np.asarray(xy, dtype=np.float64)
        d = np.diff(xy, axis=0)
        seg = np.hypot(d[:, 0], d[:, 1])
        keep = np.concatenate([[True], seg > 1e-9])
        xy = xy[keep]
        if heading is not None:
            heading = np.asarray(heading, dtype=np.float64)[keep]
        d = np.diff(xy, axis=0)
        s = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
        if heading is None:
            seg_h = np.arctan2(d[:, 1], d[:, 0])
            heading = np.empty(len(xy))
            heading[0], heading[-1] = seg_h[0], seg_h[-1]
            if len(xy) > 2:  # the mean of the two adjacent segment headings
                heading[1:-1] = seg_h[:-1] + 0.5 * wrap_angle(seg_h[1:] - seg_h[:-1])
            heading = np.unwrap(heading)
        return cls(xy=xy, s=s, heading=heading)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def interp(self, s_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points and headings at arc lengths ``s_query [...]`` (clamped to the path) -> ([..., 2], [...])."""
        sq = np.clip(s_query, 0.0, self.s[-1])
        x = np.interp(sq, self.s, self.xy[:, 0])
        y = np.interp(sq, self.s, self.xy[:, 1])
        h = np.interp(sq, self.s, self.heading)
        # beyond the ends: extend straight along the end heading
        over = s_query - sq
        x = x + over * np.cos(h)
        y = y + over * np.sin(h)
        return np.stack([x, y], axis=-1), h

    def curvature(self) -> np.ndarray:
        """Per-vertex curvature ``[n]`` (1/m) from heading differences."""
        dh = np.gradient(self.heading, self.s) if len(self.s) > 2 else np.zeros(len(self.s))
        return dh

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and signed lateral offset (left +) of the closest path point to ``points [M, 2]``.

        The candidate segments are the ones beside the 4 nearest vertices (a KD-tree query), which is
        exact for points nearer to the path than its radius of curvature."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        n_seg = len(self.xy) - 1
        k_near = min(4, len(self.xy))
        _, vert = self._tree().query(points, k=k_near)
        vert = np.asarray(vert).reshape(len(points), k_near)
        cand = np.clip(np.concatenate([vert - 1, vert], axis=1), 0, n_seg - 1)  # [M, 2k]
        a = self.xy[cand]  # [M, 2k, 2]
        d = self.xy[cand + 1] - a
        seg_len2 = np.maximum((d**2).sum(-1), 1e-12)
        rel = points[:, None, :] - a
        t = np.clip((rel * d).sum(-1) / seg_len2, 0.0, 1.0)
        dist2 = ((rel - t[..., None] * d) ** 2).sum(-1)
        j = dist2.argmin(axis=1)
        idx = np.arange(len(points))
        k = cand[idx, j]
        s = self.s[k] + t[idx, j] * np.sqrt(seg_len2[idx, j])
        cross = d[idx, j, 0] * rel[idx, j, 1] - d[idx, j, 1] * rel[idx, j, 0]
        lat = np.sqrt(dist2[idx, j]) * np.where(cross >= 0, 1.0, -1.0)
        return s, lat

    def _tree(self) -> cKDTree:
        tree = self.__dict__.get("_kdtree")
        if tree is None:
            tree = cKDTree(self.xy)
            object.__setattr__(self, "_kdtree", tree)
        return tree

    def offset(self, lateral_m: float | np.ndarray) -> np.ndarray:
        """Points shifted by ``lateral_m`` (scalar or per-vertex ``[n]``) along the left normal -> [n, 2]."""
        n = np.stack([-np.sin(self.heading), np.cos(self.heading)], axis=-1)
        return self.xy + np.asarray(lateral_m, dtype=np.float64)[..., None] * n

    def resample(self, spacing_m: float) -> Path:
        """The same path at (about) uniform spacing, ends kept."""
        n = max(2, int(np.ceil(self.length_m / spacing_m)) + 1)
        sq = np.linspace(0.0, self.length_m, n)
        xy, h = self.interp(sq)
        return Path(xy=xy, s=sq, heading=h)

    def transformed(self, pose: np.ndarray) -> Path:
        """This path mapped by the SE(2) transform ``pose = (x, y, theta)``."""
        return Path(xy=apply_se2(pose, self.xy), s=self.s.copy(), heading=self.heading + pose[2])


def concat_paths(paths: Sequence[Path]) -> Path:
    """Join paths end to start (the duplicate junction point is dropped)."""
    xy = [paths[0].xy]
    h = [paths[0].heading]
    for p in paths[1:]:
        xy.append(p.xy[1:])
        h.append(p.heading[1:])
    heading = np.unwrap(np.concatenate(h))
    return Path.from_xy(np.concatenate(xy), heading=heading)


def integrate_curvature(start: np.ndarray, *, lengths_m: Sequence[float],
                        curvatures: Sequence[tuple[float, float]], step_m: float = 0.25) -> Path:
    """A path whose curvature varies linearly within each piece (lines, arcs and clothoids).

    Args:
        start: ``(x, y, heading)`` of the first point.
        lengths_m: length of each piece.
        curvatures: ``(kappa_start, kappa_end)`` of each piece (1/m, left +).
        step_m: integration step (midpoint rule on heading).
    """
    xs, ys, hs = [float(start[0])], [float(start[1])], [float(start[2])]
    for length, (k0, k1) in zip(lengths_m, curvatures):
        n = max(1, int(np.ceil(length / step_m)))
        ds = length / n
        u = (np.arange(n) + 0.5) / n
        kappa_mid = k0 + (k1 - k0) * u
        # exact heading at step ends; positions with the mid-step heading
        h_end = hs[-1] + np.cumsum(kappa_mid * ds)
        h_mid = h_end - 0.5 * kappa_mid * ds
        x = xs[-1] + np.cumsum(ds * np.cos(h_mid))
        y = ys[-1] + np.cumsum(ds * np.sin(h_mid))
        xs.extend(x.tolist())
        ys.extend(y.tolist())
        hs.extend(h_end.tolist())
    return Path.from_xy(np.stack([xs, ys], axis=-1), heading=np.array(hs))


def apply_se2(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Map local points ``xy [..., 2]`` by the transform ``pose (x, y, theta)`` -> [..., 2]."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([pose[0] + c * xy[..., 0] - s * xy[..., 1],
                     pose[1] + s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def to_local(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Inverse of `apply_se2`: global points ``[..., 2]`` into the frame of ``pose``."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = xy[..., 0] - pose[0], xy[..., 1] - pose[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def poses_to_local(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Global poses ``[..., 3]`` into the frame of ``origin [3]`` (heading wrapped)."""
    xy = to_local(origin, poses[..., :2])
    return np.concatenate([xy, wrap_angle(poses[..., 2:3] - origin[2])], axis=-1)


def box_corners(center_xy: np.ndarray, heading: np.ndarray, length_m: np.ndarray,
                width_m: np.ndarray) -> np.ndarray:
    """Corners FL, RL, RR, FR of oriented boxes.

    Shapes:
        center_xy [..., 2], heading [...], length_m / width_m broadcastable to [...] -> [..., 4, 2]
    """
    f = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    left = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    hl = (np.asarray(length_m) / 2)[..., None]
    hw = (np.asarray(width_m) / 2)[..., None]
    c = center_xy
    return np.stack([c + hl * f + hw * left, c - hl * f + hw * left,
                     c - hl * f - hw * left, c + hl * f - hw * left], axis=-2)


def ego_corners(rear_axle_pose: np.ndarray, *, margin_m: float = 0.0) -> np.ndarray:
    """Ego footprint corners ``[..., 4, 2]`` from rear-axle poses ``[..., 3]`` (Pacifica)."""
    h = rear_axle_pose[..., 2]
    c = rear_axle_pose[..., :2] + REAR_AXLE_TO_CENTER_M * np.stack([np.cos(h), np.sin(h)], axis=-1)
    return box_corners(c, h, EGO_LENGTH_M + 2 * margin_m, EGO_WIDTH_M + 2 * margin_m)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of convex quadrilaterals (touching counts as overlap).

    Shapes:
        a [..., 4, 2], b [..., 4, 2] (broadcast) -> bool [...]
    """
    a, b = np.broadcast_arrays(a, b)
    separated = np.zeros(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=-2) - poly  # [..., 4, 2]
        normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)
        pa = np.einsum("...kd,...jd->...kj", normals, a)  # [..., 4 axes, 4 points]
        pb = np.einsum("...kd,...jd->...kj", normals, b)
        gap = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
        separated |= gap.any(-1)
    return ~separated


def smoothstep(u: np.ndarray) -> np.ndarray:
    """Quintic 0 -> 1 blend with zero first and second derivatives at the ends."""
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u**2)

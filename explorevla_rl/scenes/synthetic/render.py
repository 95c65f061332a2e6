"""Front-camera RGB and metric depth of any `Scene`, by per-pixel ray casting (numpy, vectorized).

A pinhole camera sits on the ego (1.6 m ahead of the rear axle, 1.6 m high, looking forward). Each pixel's
ray hits either an agent box (slab test, Lambert shading), the ground plane (asphalt inside ROADBLOCK /
INTERSECTION polygons, a lighter tone on CARPARK_AREA, grass elsewhere, white lane markings: solid on
the road edge, dashed between lanes) or the sky. Depth is the camera z-depth in metres, capped at
`MAX_DEPTH_M`. Only the scene's own data is used (map polygons, agents at the frame), so the same
function draws the future frame for any trajectory.

Example:
    >>> import torch
    >>> from explorevla_rl.scenes.synthetic.world import generate_scene
    >>> from explorevla_rl.scenes.synthetic.render import render_future
    >>> scene = generate_scene(seed=0, road_type="straight", image_hw=(16, 28))
    >>> rgb, depth = render_future(scene, scene.expert_poses)
    >>> bool(torch.equal(rgb, scene.future_image[0])), rgb.dtype, depth.shape
    (True, torch.uint8, torch.Size([16, 28]))
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from explorevla_rl import defaults, schema
from explorevla_rl.angles import wrap_angle
from explorevla_rl.scenes.synthetic.geometry import to_local

CAMERA_X_M = 1.6  # camera position in the rear-axle frame
CAMERA_Z_M = 1.6
HFOV_DEG = 64.0
MAX_DEPTH_M = 100.0
MARKING_RANGE_M = 70.0  # lane markings are drawn on road points nearer than this
MARKING_HALF_WIDTH_M = 0.08
CHECKER_M = 3.0  # the grass checkerboard's square
DASH_M = 3.0  # dashed markings: dashes of DASH_M, gaps of twice that
PIECE_M = 3.0  # lane markings are cut into pieces of at most this length for the nearest-piece search
_MARK_NEIGHBOURS = 6

SKY_TOP = np.array([70.0, 120.0, 200.0])
SKY_HORIZON = np.array([180.0, 205.0, 230.0])
GRASS = np.array([86.0, 122.0, 64.0])
ASPHALT = np.array([78.0, 78.0, 84.0])
CARPARK = np.array([112.0, 106.0, 98.0])
MARKING = np.array([235.0, 235.0, 225.0])
CLASS_COLOUR = {
    schema.AgentClass.VEHICLE: (40.0, 90.0, 200.0), schema.AgentClass.PEDESTRIAN: (220.0, 60.0, 60.0),
    schema.AgentClass.BICYCLE: (230.0, 160.0, 40.0), schema.AgentClass.TRAFFIC_CONE: (250.0, 120.0, 20.0),
    schema.AgentClass.BARRIER: (200.0, 200.0, 60.0), schema.AgentClass.CZONE_SIGN: (250.0, 200.0, 0.0),
    schema.AgentClass.GENERIC_OBJECT: (150.0, 150.0, 150.0),
}
LIGHT_DIR = np.array([-0.35, 0.45, 0.82]) / np.linalg.norm([-0.35, 0.45, 0.82])
# camera axes (x right, y down, z forward) expressed in the rear-axle frame (x forward, y left, z up)
_CAM_TO_EGO_ROT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera_intrinsics(image_hw: tuple[int, int]) -> np.ndarray:
    """Pinhole matrix ``[3, 3]`` (square pixels, principal point at the centre)."""
    h, w = image_hw
    f = (w / 2) / np.tan(np.deg2rad(HFOV_DEG) / 2)
    return np.array([[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]])


def camera_extrinsics() -> np.ndarray:
    """Camera -> rear-axle transform ``[4, 4]``."""
    m = np.eye(4)
    m[:3, :3] = _CAM_TO_EGO_ROT
    m[:3, 3] = [CAMERA_X_M, 0.0, CAMERA_Z_M]
    return m


def camera_rays(image_hw: tuple[int, int]) -> np.ndarray:
    """Ray directions ``[H*W, 3]`` in the rear-axle frame, scaled so that the camera z component is 1."""
    h, w = image_hw
    k = camera_intrinsics(image_hw)
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    d_cam = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1)
    return d_cam.reshape(-1, 3) @ _CAM_TO_EGO_ROT.T


def _points_in_polygons(pts: np.ndarray, rings: list[np.ndarray]) -> np.ndarray:
    """Even-odd test of points ``[P, 2]`` against polygons -> bool [P, Q]."""
    out = np.zeros((len(pts), len(rings)), dtype=bool)
    for q, ring in enumerate(rings):
        lo, hi = ring.min(0), ring.max(0)
        in_box = (pts[:, 0] >= lo[0]) & (pts[:, 0] <= hi[0]) & (pts[:, 1] >= lo[1]) & (pts[:, 1] <= hi[1])
        cand = np.nonzero(in_box)[0]
        if len(cand) == 0:
            continue
        a, b = ring, np.roll(ring, -1, axis=0)
        px, py = pts[cand, 0:1], pts[cand, 1:2]
        straddle = (a[None, :, 1] > py) != (b[None, :, 1] > py)
        dy = b[:, 1] - a[:, 1]
        dy = np.where(np.abs(dy) < 1e-12, 1e-12, dy)
        x_cross = a[None, :, 0] + (py - a[None, :, 1]) * ((b[:, 0] - a[:, 0]) / dy)[None]
        out[cand, q] = (straddle & (px < x_cross)).sum(-1) % 2 == 1
    return out


def _on_cpu(scene):
    """The scene with its tensors on the CPU (the renderer is numpy)."""
    device = scene.device
    return scene if device is None or device.type == "cpu" else scene.to("cpu")


def scene_map(scene) -> dict:
    """What the renderer draws of a scene's map, in global coordinates: road rings (ROADBLOCK and
    INTERSECTION), carpark rings and the lane-marking segments ``[S, 2, 2]`` with their dashed flags."""
    scene = _on_cpu(scene)
    xy = scene.polygon_xy.numpy()
    nv = scene.polygon_num_vertices.numpy()
    layer = scene.polygon_layer.numpy()
    rings: dict[int, list[np.ndarray]] = {int(m): [] for m in schema.MapLayer}
    for q in range(len(nv)):
        if layer[q] >= 0 and nv[q] >= 3:
            rings[int(layer[q])].append(xy[q, : nv[q]])
    road = rings[schema.MapLayer.ROADBLOCK] + rings[schema.MapLayer.INTERSECTION]
    drivable = road + rings[schema.MapLayer.CARPARK_AREA]
    seg, dashed, along = marking_pieces(rings[schema.MapLayer.LANE], drivable)
    tree = cKDTree(seg.mean(axis=1)) if len(seg) else None
    return {"road": road, "carpark": rings[schema.MapLayer.CARPARK_AREA], "segments": seg, "dashed": dashed,
            "along": along, "tree": tree}


def marking_pieces(lanes: list[np.ndarray],
                   drivable: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The lane markings the camera draws, cut into pieces of at most `PIECE_M`: their segments
    ``[P, 2, 2]``, whether each is dashed ``[P]`` (between lanes; solid on the road edge) and where along
    its marking each piece starts ``[P]`` (metres: the dash pattern's phase)."""
    segments, dashed = _marking_segments(lanes, drivable)
    pieces, piece_dashed, piece_along = [], [], []
    for (a, b), dash in zip(segments, dashed):
        length = float(np.hypot(*(b - a)))
        n = max(1, int(np.ceil(length / PIECE_M)))
        u = np.linspace(0.0, 1.0, n + 1)
        pts = a[None] + u[:, None] * (b - a)[None]
        pieces.append(np.stack([pts[:-1], pts[1:]], axis=1))
        piece_dashed.append(np.full(n, dash))
        piece_along.append(u[:-1] * length)
    if not pieces:
        return np.zeros((0, 2, 2)), np.zeros(0, dtype=bool), np.zeros(0)
    return np.concatenate(pieces), np.concatenate(piece_dashed), np.concatenate(piece_along)


def _marking_segments(lanes: list[np.ndarray], drivable: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Lane edges along the driving direction (edges across a lane, at its ends, are left out).

    Returns segments [S, 2, 2] and dashed [S] (True between lanes, False on the road edge)."""
    segs = []
    for ring in lanes:
        a, b = ring, np.roll(ring, -1, axis=0)
        d = b - a
        length = np.hypot(d[:, 0], d[:, 1])
        u = d / np.maximum(length, 1e-9)[:, None]
        cos_prev = np.abs((u * np.roll(u, 1, axis=0)).sum(-1))
        cos_next = np.abs((u * np.roll(u, -1, axis=0)).sum(-1))
        across = (cos_prev < 0.5) & (cos_next < 0.5)
        if len(ring) == 4:  # a rectangle: its two short sides are the ends
            across = length <= np.sort(length)[1] + 1e-9
        keep = ~across & (length > 1e-6)
        segs.append(np.stack([a[keep], b[keep]], axis=1))
    if not segs:
        return np.zeros((0, 2, 2)), np.zeros(0, dtype=bool)
    seg = np.concatenate(segs)
    # drop duplicates (shared edges appear in both lanes)
    key = np.round(np.sort(seg.reshape(-1, 4)[:, [0, 1, 2, 3]].reshape(-1, 2, 2), axis=1).reshape(-1, 4), 3)
    _, first = np.unique(key, axis=0, return_index=True)
    seg = seg[np.sort(first)]
    mid = seg.mean(axis=1)
    d = seg[:, 1] - seg[:, 0]
    n = np.stack([-d[:, 1], d[:, 0]], axis=-1) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    probe = np.concatenate([mid + 0.4 * n, mid - 0.4 * n])
    inside = _points_in_polygons(probe, drivable).any(-1)
    dashed = inside[: len(seg)] & inside[len(seg):]
    return seg, dashed


def _agents_at(scene, frame_index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Agent poses [A, 3] (global), sizes [A, 3], classes [A] at a 10 Hz frame (constant-velocity
    extrapolation before frame 0 and after the last frame)."""
    T = scene.agent_pose.shape[-2]
    k = int(np.clip(frame_index, 0, T - 1))
    pose = scene.agent_pose[:, k].numpy().copy()
    dt = (frame_index - k) * schema.CONTEXT_INTERVAL_S
    pose[:, :2] += dt * scene.agent_velocity_mps[:, k].numpy()
    present = scene.agent_present[:, k].numpy() & scene.agent_valid.numpy()
    return pose[present], scene.agent_size_m.numpy()[present], scene.agent_class.numpy()[present], present


def render_camera(scene, ego_pose_global: torch.Tensor | np.ndarray, frame_index: int, *,
                  image_hw: tuple[int, int],
                  map_data: dict | None = None,
                  draw_agents: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw the front camera at ``ego_pose_global`` (rear axle, ``[3]`` f64) and 10 Hz frame ``frame_index``.

    ``map_data`` is `scene_map` of the scene (computed when not given). ``draw_agents=False`` leaves the
    agent boxes out (what is behind them, road or sky, is drawn instead): the pixels where the two
    renders differ in depth are the agents' pixels.

    Shapes:
        -> rgb uint8 [3, H, W], depth_m float32 [H, W]
    """
    device = scene.device if scene.device is not None else torch.device("cpu")
    scene = _on_cpu(scene)
    ego = np.asarray(torch.as_tensor(ego_pose_global, dtype=torch.float64).cpu().numpy(), dtype=np.float64)
    h, w = image_hw
    md = map_data if map_data is not None else scene_map(scene)
    rays = camera_rays(image_hw)  # [P, 3]
    origin = np.array([CAMERA_X_M, 0.0, CAMERA_Z_M])
    depth = np.full(len(rays), MAX_DEPTH_M)
    # sky gradient by elevation
    elev = np.clip(rays[:, 2] / np.hypot(rays[:, 0], rays[:, 1]), 0.0, 0.6) / 0.6
    rgb = SKY_HORIZON[None] * (1 - elev[:, None]) + SKY_TOP[None] * elev[:, None]
    # ground
    ground = rays[:, 2] < -1e-6
    t_ground = np.where(ground, -CAMERA_Z_M / np.where(ground, rays[:, 2], -1.0), np.inf)
    ground &= t_ground < MAX_DEPTH_M * 1.5
    gi = np.nonzero(ground)[0]
    gp = origin[None, :2] + t_ground[gi, None] * rays[gi, :2]  # [G, 2] ego frame
    colour = np.repeat(GRASS[None], len(gi), axis=0)
    world = gp @ np.array([[np.cos(ego[2]), np.sin(ego[2])], [-np.sin(ego[2]), np.cos(ego[2])]]) + ego[:2]
    checker = (np.floor(world[:, 0] / CHECKER_M) + np.floor(world[:, 1] / CHECKER_M)) % 2
    colour = colour * (0.92 + 0.08 * checker)[:, None]
    if md["carpark"]:
        colour[_points_in_polygons(world, md["carpark"]).any(-1)] = CARPARK
    on_road = _points_in_polygons(world, md["road"]).any(-1)
    colour[on_road] = ASPHALT
    near = np.nonzero(on_road & (t_ground[gi] < MARKING_RANGE_M))[0]  # markings on nearby road points
    if md["tree"] is not None and len(near):
        seg = md["segments"]
        k = min(_MARK_NEIGHBOURS, len(seg))
        # the nearest piece midpoints (a point within 0.5 m of a piece is within 2 m of its midpoint)
        _, cand = md["tree"].query(world[near], k=k, distance_upper_bound=PIECE_M / 2 + 0.5)
        cand = np.asarray(cand).reshape(len(near), k)
        valid = cand < len(seg)
        cand = np.where(valid, cand, 0)
        a = seg[cand, 0]  # [G', k, 2]
        d = seg[cand, 1] - a
        len2 = np.maximum((d**2).sum(-1), 1e-12)
        rel = world[near][:, None, :] - a
        tt = np.clip((rel * d).sum(-1) / len2, 0.0, 1.0)
        dist = np.hypot(*np.moveaxis(rel - tt[..., None] * d, -1, 0))  # [G', k]
        along = md["along"][cand] + tt * np.sqrt(len2)
        on_dash = ~md["dashed"][cand] | ((np.floor(along / DASH_M) % 3) == 0)
        footprint = t_ground[gi[near]] / camera_intrinsics(image_hw)[0, 0] * 1.5  # metres per pixel
        half = np.maximum(MARKING_HALF_WIDTH_M, footprint / 2)[:, None]
        weight = np.clip(MARKING_HALF_WIDTH_M / half, 0.0, 1.0)
        strength = (weight * ((dist < half) & on_dash & valid)).max(-1)
        colour[near] = colour[near] * (1 - strength[:, None]) + MARKING[None] * strength[:, None]
    rgb[gi] = colour
    depth[gi] = np.minimum(t_ground[gi], MAX_DEPTH_M)
    # agent boxes
    pose, size, cls, _ = _agents_at(scene, frame_index)
    if len(pose) and draw_agents:
        centre = to_local(ego, pose[:, :2])  # [A, 2]
        yaw = wrap_angle(pose[:, 2] - ego[2])
        c, s = np.cos(yaw), np.sin(yaw)
        o = origin[None, :2] - centre  # ray origin relative to each box [A, 2]
        ox = c * o[:, 0] + s * o[:, 1]
        oy = -s * o[:, 0] + c * o[:, 1]
        dx = c[:, None] * rays[None, :, 0] + s[:, None] * rays[None, :, 1]  # [A, P]
        dy = -s[:, None] * rays[None, :, 0] + c[:, None] * rays[None, :, 1]
        dz = np.broadcast_to(rays[None, :, 2], dx.shape)
        lo = np.stack([-size[:, 0] / 2, -size[:, 1] / 2, np.zeros(len(size))], -1)  # [A, 3]
        hi = np.stack([size[:, 0] / 2, size[:, 1] / 2, size[:, 2]], -1)
        ro = np.stack([ox, oy, np.full_like(ox, CAMERA_Z_M)], -1)  # [A, 3]
        rd = np.stack([dx, dy, dz], -1)  # [A, P, 3]
        safe = np.where(np.abs(rd) < 1e-12, 1e-12, rd)
        t1 = (lo[:, None] - ro[:, None]) / safe
        t2 = (hi[:, None] - ro[:, None]) / safe
        tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
        t_near, axis = tmin.max(-1), tmin.argmax(-1)  # [A, P]
        t_far = tmax.min(-1)
        hit = (t_near <= t_far) & (t_near > 0.05)
        t_hit = np.where(hit, t_near, np.inf)
        best = t_hit.argmin(0)  # [P]
        t_best = t_hit[best, np.arange(len(rays))]
        front = t_best < depth
        if front.any():
            idx = np.nonzero(front)[0]
            b = best[idx]
            ax = axis[b, idx]
            sign = -np.sign(rd[b, idx, ax])  # the face normal points against the ray
            normal_local = np.zeros((len(idx), 3))
            normal_local[np.arange(len(idx)), ax] = sign
            nx = c[b] * normal_local[:, 0] - s[b] * normal_local[:, 1]
            ny = s[b] * normal_local[:, 0] + c[b] * normal_local[:, 1]
            lam = nx * LIGHT_DIR[0] + ny * LIGHT_DIR[1] + normal_local[:, 2] * LIGHT_DIR[2]
            lam = np.clip(lam, 0.0, 1.0)
            base = np.array([CLASS_COLOUR[schema.AgentClass(int(k))] for k in cls])[b]
            rgb[idx] = base * (0.45 + 0.55 * lam)[:, None]
            depth[idx] = t_best[idx]
    img = np.clip(np.rint(rgb), 0, 255).astype(np.uint8).reshape(h, w, 3).transpose(2, 0, 1)
    depth_img = depth.reshape(h, w).astype(np.float32)
    return torch.from_numpy(np.ascontiguousarray(img)).to(device), torch.from_numpy(depth_img).to(device)


def pose_at(trajectory: np.ndarray, t_s: float, *, interval_s: float) -> np.ndarray:
    """Interpolate a rear-axle-frame trajectory ``[P, 3]`` (poses at ``interval_s * (1..P)``, the origin at
    t = 0) at time ``t_s`` -> [3]."""
    poses = np.concatenate([np.zeros((1, 3)), trajectory], axis=0)
    times = interval_s * np.arange(len(poses))
    heading = np.unwrap(poses[:, 2])
    return np.array([np.interp(t_s, times, poses[:, 0]), np.interp(t_s, times, poses[:, 1]),
                     wrap_angle(np.interp(t_s, times, heading))])


def render_future(scene, trajectory: torch.Tensor | np.ndarray, *, horizon_s: float = 0.5,
                  interval_s: float = schema.POSE_INTERVAL_S,
                  image_hw: tuple[int, int] | None = None,
                  map_data: dict | None = None,
                  draw_agents: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """The camera frame ``horizon_s`` ahead if the ego drives ``trajectory`` (``[P, 3]``, current rear-axle
    frame, poses every ``interval_s``). Works for any scene and any trajectory (``draw_agents``: as in
    `render_camera`)."""
    traj = torch.as_tensor(trajectory, dtype=torch.float64).cpu().numpy()
    if traj.ndim != 2 or traj.shape[1] != 3:
        raise ValueError(f"trajectory has shape {tuple(traj.shape)}, expected (P, 3) in the rear-axle frame")
    rel = pose_at(traj, horizon_s, interval_s=interval_s)
    ego0 = scene.ego_pose_global().detach().cpu().numpy()
    c, s = np.cos(ego0[2]), np.sin(ego0[2])
    pose = np.array([ego0[0] + c * rel[0] - s * rel[1], ego0[1] + s * rel[0] + c * rel[1],
                     wrap_angle(ego0[2] + rel[2])])
    hw = image_hw if image_hw is not None else tuple(scene.future_image.shape[-2:])
    frame = round(horizon_s / schema.CONTEXT_INTERVAL_S)
    return render_camera(scene, pose, frame, image_hw=hw, map_data=map_data, draw_agents=draw_agents)


def render_frames(scene, *, image_hw: tuple[int, int], past_frames: int = defaults.NUM_PAST_FRAMES,
                  draw_agents: bool = True,
                  map_data: dict | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A scene's ``past_frames`` past frames (t0 - 0.5 s each, oldest first), its current frame and its
    future frame (+0.5 s along the expert), in that order. The past frames stand at the ego history's
    poses, so ``past_frames`` is at most ``schema.NUM_EGO_HISTORY - 1`` (3: back to t0 - 1.5 s); the
    agents there are their logged states extrapolated back at constant velocity. ``draw_agents``: as in
    `render_camera`; with it False, the frames of the same scene without agents.

    Shapes:
        -> rgb uint8 [past_frames + 2, 3, H, W], depth_m float32 [past_frames + 2, H, W]
    """
    check_past_frames(past_frames)
    step = round(schema.EGO_HISTORY_INTERVAL_S / schema.CONTEXT_INTERVAL_S)  # 10 Hz frames per history step
    md = map_data if map_data is not None else scene_map(scene)
    frames = [render_camera(scene, scene.ego_pose[-1 - k], -k * step, image_hw=image_hw, map_data=md,
                            draw_agents=draw_agents)
              for k in range(past_frames, -1, -1)]  # oldest .. current
    frames.append(render_future(scene, scene.expert_poses, image_hw=image_hw, map_data=md,
                                draw_agents=draw_agents))
    return torch.stack([f[0] for f in frames]), torch.stack([f[1] for f in frames])


def check_past_frames(past_frames: int) -> None:
    """Refuse a number of past camera frames the ego history cannot place (0 .. 3)."""
    top = schema.NUM_EGO_HISTORY - 1
    if isinstance(past_frames, bool) or not isinstance(past_frames, int) or not 0 <= past_frames <= top:
        raise ValueError(f"past_frames must be an int from 0 to {top} (the ego history reaches back "
                         f"{top * schema.EGO_HISTORY_INTERVAL_S:g} s), got {past_frames!r}")


def render_scene_frames(scene, *, image_hw: tuple[int, int],
                        past_frames: int = defaults.NUM_PAST_FRAMES) -> None:
    """Fill a scene's camera frames (``past_frames`` past ones and the current one) and its future frame
    (+0.5 s along the expert) in place."""
    rgb, depth = render_frames(scene, image_hw=image_hw, past_frames=past_frames)
    scene.camera_image = rgb[:-1]
    scene.camera_depth_m = depth[:-1]
    scene.future_image = rgb[-1:]
    scene.future_depth_m = depth[-1:]
    scene.camera_intrinsics = torch.tensor(camera_intrinsics(image_hw), dtype=torch.float32)
    scene.camera_extrinsics = torch.tensor(camera_extrinsics(), dtype=torch.float32)

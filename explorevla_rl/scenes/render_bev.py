"""A bird's-eye picture of one scene (map by layer, agents, trajectories) beside its camera frame and depth.

Example:
    >>> import tempfile, pathlib
    >>> from explorevla_rl.scenes.synthetic import generate_scene
    >>> from explorevla_rl.scenes.render_bev import render_bev
    >>> scene = generate_scene(seed=0, road_type="straight", image_hw=(16, 28))
    >>> out = render_bev(scene, pathlib.Path(tempfile.mkdtemp()) / "bev.png")
    >>> out.exists()
    True
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.patches import Polygon as PolygonPatch

from explorevla_rl import schema

_LAYER_STYLE = {
    schema.MapLayer.ROADBLOCK: dict(facecolor="#d9d9d9", edgecolor="#9a9a9a", lw=0.6, zorder=1),
    schema.MapLayer.INTERSECTION: dict(facecolor="#cfd8e3", edgecolor="#7f8fa6", lw=0.6, zorder=1),
    schema.MapLayer.CARPARK_AREA: dict(facecolor="#e6dccb", edgecolor="#a89c84", lw=0.6, zorder=1),
    schema.MapLayer.LANE: dict(facecolor="none", edgecolor="#ffffff", lw=0.8, zorder=2),
    schema.MapLayer.LANE_CONNECTOR: dict(facecolor="none", edgecolor="#b0b7c3", lw=0.4, ls=":", zorder=2),
}
_CLASS_COLOUR = {schema.AgentClass.VEHICLE: "#2a5bd7", schema.AgentClass.PEDESTRIAN: "#d73a3a",
                 schema.AgentClass.BICYCLE: "#e69a28", schema.AgentClass.TRAFFIC_CONE: "#f07814",
                 schema.AgentClass.BARRIER: "#c8c83c", schema.AgentClass.CZONE_SIGN: "#f0c800",
                 schema.AgentClass.GENERIC_OBJECT: "#969696"}


def _to_ego(ego: np.ndarray, xy: np.ndarray) -> np.ndarray:
    c, s = np.cos(ego[2]), np.sin(ego[2])
    d = xy - ego[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def _box(center: np.ndarray, yaw: float, length: float, width: float) -> np.ndarray:
    f = np.array([np.cos(yaw), np.sin(yaw)])
    left = np.array([-np.sin(yaw), np.cos(yaw)])
    return np.stack([center + length / 2 * f + width / 2 * left, center - length / 2 * f + width / 2 * left,
                     center - length / 2 * f - width / 2 * left, center + length / 2 * f - width / 2 * left])


def render_bev(scene, out_png: str | Path, *, trajectories: dict[str, torch.Tensor] | None = None,
               radius_m: float = 60.0) -> Path:
    """Write a PNG: the map around the ego (ego frame, x forward = up), agents at t0 with their future
    faded, the expert and reference trajectories (and ``trajectories``, rear-axle frame ``[P, 3]``), beside
    the current camera frame and depth map. Returns the path written."""
    if scene.batch_dims != 0:
        raise ValueError("render_bev takes one scene (batch_size []); index the batch first")
    out_png = Path(out_png)
    if scene.device is not None and scene.device.type != "cpu":
        scene = scene.to("cpu")
    ego = scene.ego_pose_global().numpy()
    fig = plt.figure(figsize=(12, 6.2))
    ax = fig.add_axes((0.03, 0.05, 0.45, 0.88))
    # map: plot in a frame where the ego heads up the page (x_plot = -y_ego, y_plot = x_ego)
    def page(p: np.ndarray) -> np.ndarray:
        return np.stack([-p[..., 1], p[..., 0]], axis=-1)

    lights_red_now = {int(q): bool(r[0]) for q, r, v in zip(scene.light_polygon_index, scene.light_red,
                                                            scene.light_valid) if v}
    order = np.argsort([_LAYER_STYLE[schema.MapLayer(int(layer))]["zorder"] if layer >= 0 else 9
                        for layer in scene.polygon_layer.tolist()], kind="stable")
    for q in order:
        layer = int(scene.polygon_layer[q])
        if layer < 0:
            continue
        ring = page(_to_ego(ego, scene.polygon_xy[q, : int(scene.polygon_num_vertices[q])].numpy()))
        style = dict(_LAYER_STYLE[schema.MapLayer(layer)])
        lit = int(q) in lights_red_now and bool(scene.polygon_on_route[q])
        if layer == schema.MapLayer.LANE_CONNECTOR and lit:
            style.update(edgecolor="#d62728" if lights_red_now[int(q)] else "#2ca02c", lw=1.0, ls="-")
        ax.add_patch(PolygonPatch(ring, closed=True, **style))
    cl = page(_to_ego(ego, scene.centerline[scene.centerline_valid, :2].numpy()))
    ax.plot(cl[:, 0], cl[:, 1], color="#ff9896", lw=0.8, ls="--", zorder=3, label="route centerline")
    for i in range(scene.agent_pose.shape[0]):
        if not bool(scene.agent_valid[i]):
            continue
        cls = schema.AgentClass(int(scene.agent_class[i]))
        size = scene.agent_size_m[i].numpy()
        frames = np.nonzero(scene.agent_present[i].numpy())[0]
        for k in frames[frames % 10 == 0]:
            pose = scene.agent_pose[i, k].numpy()
            c = _to_ego(ego, pose[:2])
            box = page(_box(c, pose[2] - ego[2], size[0], size[1]))
            alpha = 0.9 if k == 0 else 0.12
            ax.add_patch(PolygonPatch(box, closed=True, facecolor=_CLASS_COLOUR[cls], edgecolor="k",
                                      lw=0.4 if k == 0 else 0.0, alpha=alpha, zorder=4))
    # ego footprint (Pacifica) at t0
    ego_box = page(_box(np.array([1.461, 0.0]), 0.0, 5.176, 2.297))
    ax.add_patch(PolygonPatch(ego_box, closed=True, facecolor="#17becf", edgecolor="k", lw=0.8, zorder=5))
    trajs = {"expert": scene.expert_poses, "reference": scene.reference_poses[scene.reference_valid]}
    trajs.update(trajectories or {})
    colours = iter(["#111111", "#9467bd", "#d62728", "#2ca02c", "#8c564b", "#e377c2"])
    for name, traj in trajs.items():
        t = page(torch.as_tensor(traj, dtype=torch.float64).detach().cpu().numpy()[:, :2])
        t = np.concatenate([np.zeros((1, 2)), t])
        ax.plot(t[:, 0], t[:, 1], marker="o" if len(t) <= 12 else None, ms=3, lw=1.4, color=next(colours),
                zorder=6, label=name)
    ax.set_xlim(-radius_m * 0.6, radius_m * 0.6)
    ax.set_ylim(-radius_m * 0.35, radius_m * 0.85)
    ax.set_aspect("equal")
    ax.set_facecolor("#a8c99a")
    ax.legend(loc="lower right", fontsize=7)
    title = [scene.scene_type, scene.token, f"command: {scene.command_text}" if scene.command_text else ""]
    ax.set_title(" | ".join(part for part in title if part), fontsize=9)
    ax.set_xlabel("-y (m, ego frame)")
    ax.set_ylabel("x (m, ego frame)")
    if scene.camera_image.numel():
        ax_img = fig.add_axes((0.52, 0.52, 0.46, 0.42))
        ax_img.imshow(scene.camera_image[-1].permute(1, 2, 0).numpy())
        ax_img.set_title("front camera, t0", fontsize=9)
        ax_img.axis("off")
        ax_d = fig.add_axes((0.52, 0.05, 0.46, 0.42))
        im = ax_d.imshow(scene.camera_depth_m[-1].numpy(), cmap="magma_r", vmin=0.0,
                         vmax=float(scene.camera_depth_m[-1].max()))
        fig.colorbar(im, ax=ax_d, fraction=0.03, label="depth (m)")
        ax_d.set_title("metric depth, t0", fontsize=9)
        ax_d.axis("off")
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
